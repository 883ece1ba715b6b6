"""The immutable parts the services publish on the hub (frozen dataclasses, read-only arrays).

Each service owns one part and is the only writer of it: :class:`MotionPart` (motion),
:class:`FramesPart` (previews), :class:`RunsPart` (runs); :class:`SetupPart` holds the
robot configuration and the camera calibration in use (swapped by a confirmed calibration).
Readers never see a half-made part: a service builds a new one and swaps the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.contracts.estimates import Estimate
from app.contracts.runs import RunProgress
from model import RobotConfig, Safety
from model.imaging.camera import Camera, registered_to_robot

GOAL_TOLERANCE = math.radians(0.2)
"""Joints within this of the goal count as there (servo resolution is 0.088 deg)."""


from model.mechanics.solver import read_only as ro  # noqa: E402, F401 - read-only float copies, for the services


@dataclass(frozen=True, eq=False)
class SetupPart:
    """The robot model and the cameras' calibration in use."""

    config: RobotConfig
    config_source: str
    calibrated: bool
    """The configuration comes from a model calibration (not the nominal values)."""
    cameras: tuple[Camera, ...]
    calibration_source: str
    version: int = 0
    model_uncertainty: Any = None
    """What the model calibration in use left of the model's parameter errors
    (:class:`model.estimation.ModelUncertainty`), the estimates' model covariance; None: the
    design spread (an uncalibrated model, or cameras calibrated again since)."""
    calibration_entry: dict | None = None
    """The camera calibration file's ``calibration`` entry: how the cameras were calibrated
    (None: nominal cameras, or a file that does not say)."""
    model_record: dict | None = None
    """The model calibration in use: when it was made, by which run, the residuals it reached
    (:func:`app.dashboard.calibration.model_record`; None: the configuration's file does not say)."""

    @property
    def cameras_registered(self) -> bool:
        """The camera poses come from a board on the reference fixture: the robot frame's own
        (:func:`model.imaging.camera.registered_to_robot`); a model calibration keeps them."""
        return registered_to_robot({"calibration": self.calibration_entry})


@dataclass(frozen=True, eq=False)
class ModelView:
    """The nominal model at the present joints (unloaded) and the safety rule on it."""

    converged: bool
    message: str
    platform_position: np.ndarray
    R_world_platform: np.ndarray
    rotation_vector: np.ndarray
    rod_points: np.ndarray
    """(3, N+1, 3) [m]."""
    arm_A: np.ndarray
    arm_B: np.ndarray
    safety: Safety


@dataclass(frozen=True, eq=False)
class MotionPart:
    """What the motion service knows: goals, setpoint, present joints, stop, faults, the model."""

    seq: int
    time: float
    q_goal: np.ndarray
    q_setpoint: np.ndarray
    q_present: np.ndarray
    velocity: np.ndarray
    current: np.ndarray
    read_monotonic: float
    """``time.monotonic()`` of the last good reading [s]."""
    stale: bool
    connected: bool
    fault: str
    stopped: bool
    stop_reason: str
    stop_source: str
    stop_since: float | None
    model: ModelView
    safe_band: np.ndarray
    """(3, 2) [rad]: per joint, the safe interval with the other joints where they are."""
    message: str
    message_time: float
    """Unix time the message was first shown [s]."""
    robot_name: str
    simulated: bool
    sim_force: np.ndarray | None
    moving: bool
    settled: bool
    """At the goal and still (speed below the threshold): images now show this pose."""


@dataclass(frozen=True, eq=False)
class FramesPart:
    """The latest live previews, encoded, with the model drawn over them."""

    seq: int
    time: float
    """Unix time the images were taken [s]."""
    size: tuple[int, int]
    """(width, height) of the previews [px]."""
    jpeg: tuple[bytes, ...] = field(repr=False)
    jpeg_overlay: tuple[bytes, ...] = field(repr=False)
    thumbnails: tuple[np.ndarray, ...] = field(repr=False)
    """Small RGB images with the overlay, for the scene's camera frustums."""
    q_shown: np.ndarray | None = None
    """The joints the previews show [rad]."""
    unavailable: str | None = None


@dataclass(frozen=True, eq=False)
class EstimateView:
    """An estimate as the dashboard shows it: the public record and what the scene draws."""

    record: Estimate
    rod_points: np.ndarray | None
    """The model at the estimate (3, N+1, 3) [m]: the scene's ghost."""
    q_at_capture: np.ndarray
    """The present joints when its images were taken [rad] (it is stale once they move)."""


@dataclass(frozen=True, eq=False)
class SphereView:
    """The sphere's centre as the cameras measured it (a positioning run's latest measurement)."""

    position: np.ndarray
    """[m]."""
    captured_at: float
    """Unix time of the images [s]."""
    run_id: str
    q_at_capture: np.ndarray
    """The present joints when the images were taken [rad] (it is stale once they move)."""
    target: np.ndarray | None
    """The run's target [m]."""
    setup_version: int = 0
    """The calibration it was measured with (:class:`SetupPart` version): a new one makes it stale."""


@dataclass(frozen=True, eq=False)
class Reference:
    """The unloaded reference of tared force estimates."""

    run_id: str
    captured_at: float
    q: np.ndarray
    """Its estimated joints [rad]: tared forces are fitted there."""
    q_at_capture: np.ndarray
    load_warning: str
    estimate: Any = field(repr=False)
    """The estimator's own joints estimate (images included) the tare needs."""
    setup_version: int = 0
    """The calibration (:class:`SetupPart` version) it was estimated with: a new one makes it stale."""
    capture: Any = field(default=None, repr=False)
    """Its frames (:class:`~app.dashboard.interfaces.Capture`): a recording keeps them, so that
    tared forces can be estimated again offline."""
    method: str = ""


@dataclass(frozen=True, eq=False)
class RunsPart:
    """What the runs service knows: the active run, the latest estimates, the reference."""

    seq: int
    active: RunProgress | None
    joints: EstimateView | None
    force: EstimateView | None
    latest: str | None
    reference: Reference | None
    force_history: tuple[tuple[float, float, float, float, float, float, float], ...]
    """(time, fx, fy, fz, sx, sy, sz) of recent reliable force estimates [s, N], oldest first."""
    message: str
    message_time: float
    estimators_unavailable: str | None
    sphere: SphereView | None = None
    """The cameras' latest measurement of the sphere (None: none yet)."""


@dataclass(frozen=True, eq=False)
class FusionPart:
    """The latest message of the force stream (fused, currents, vision), a few times a second."""

    seq: int
    message: Any
    """A :class:`model.fusion.messages.ForceMessage`."""


@dataclass(frozen=True, eq=False)
class TeleopPart:
    """What the teleoperation service knows: who holds control, the mapping, the force channel."""

    seq: int
    holder: Any = None
    """An :class:`app.contracts.teleop.HolderPublic` (None: nobody holds control)."""
    state: str = "idle"
    reason: str = ""
    mapping: Any = None
    """The holder's :class:`app.contracts.teleop.MappingPublic`."""
    workspace_corners: np.ndarray | None = None
    """The master's box mapped into the world (8, 3) [m] (None before its first engagement)."""
    target: np.ndarray | None = None
    """The sphere's target [m]."""
    passivity: Any = None
    """The holder's force channel (:class:`app.contracts.teleop.PassivityPublic`)."""
    stats: Any = None
    """The holder's link (:class:`app.contracts.teleop.TeleopStats`), at most a second old."""
    sessions: int = 0
    last_session: Any = None
    """The link figures of the last master session that ended."""


FORCE_HISTORY = 400
