"""The public state of the dashboard: ``GET /api/state``, every SSE event and WebSocket message.

Built from the hub's snapshot by :func:`app.dashboard.state.public_state` (the only place
that fills it), validated once per snapshot and encoded once for every reader.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .common import Public, Vec3
from .estimates import Estimate
from .runs import RunProgress
from .teleop import ControlState, HolderPublic, MappingPublic, PassivityPublic, TeleopStats

Interval = list[float]


class JointsState(Public):
    commanded_rad: Vec3
    """The last accepted goal [rad]."""
    commanded_deg: Vec3
    setpoint_rad: Vec3
    """What the servos are sent now, moving towards the goal at bounded speed [rad]."""
    setpoint_deg: Vec3
    present_rad: Vec3
    """Read from the servos [rad] (the last good reading when ``stale``)."""
    present_deg: Vec3
    moving: bool
    """True until the setpoint has reached the goal and the joints are within the goal's tolerance."""
    stale: bool
    """The present joints could not be read lately (bus outage): they are the last good reading."""
    read_age_s: float
    """Age of the present reading [s]."""
    safe_band_rad: list[Interval] = Field(..., min_length=3, max_length=3)
    """Per joint, [low, high] of the values the model finds safe with the other joints where they
    are now (the slider's band) [rad]."""
    safe_band_deg: list[Interval] = Field(..., min_length=3, max_length=3)


class SphereMeasuredState(Public):
    """The sphere's centre as the cameras measured it: the latest measurement of a vision-corrected
    positioning (``POST /api/platform/corrected``), each of its moves measured in fresh frames."""

    position_m: Vec3
    captured_at: float
    """Unix time of the images [s]."""
    run_id: str
    target_m: Vec3 | None
    """The positioning run's target [m]."""
    q_rad: Vec3
    """The present joints when the images were taken [rad]."""
    stale: bool
    """The robot has moved since (or the calibration changed): the measurement is of another pose."""
    model_minus_measured_m: Vec3 | None
    """The model's position (``platform.position_m``) minus this one [m]: the model's mismatch at
    these joints (None when stale: the two are of different poses)."""
    model_distance_m: float | None
    """Length of ``model_minus_measured_m`` [m]."""


class PlatformState(Public):
    """Where the sphere is: two positions, named, never mixed."""

    position_m: Vec3
    """The sphere's centre as the model puts it at the present joints, unloaded [m]: computed from
    the servos' readings, not measured (the model in use: nominal until a model calibration)."""
    rotation_vector_rad: Vec3
    """The model's platform orientation at the present joints [rad]."""
    measured: SphereMeasuredState | None
    """The sphere as the cameras last measured it (None: not measured since the server started)."""


class ModelState(Public):
    """The nominal model at the present joints, unloaded, and the safety rule on it."""

    converged: bool
    message: str
    max_stress_pa: float | None
    safe_stress_pa: float
    stable: bool | None
    """None: not assessed."""
    stability_reason: str
    safe: bool


class RobotState(Public):
    name: str
    simulated: bool
    connected: bool
    """False while the servo bus does not answer (the joints are then stale)."""
    fault: str
    """What is wrong with the servos or the bus now ('' if nothing)."""
    calibrated: bool
    """The model configuration comes from a calibration (joint offsets, EI), not the nominal values."""


class StopState(Public):
    active: bool
    reason: str
    source: Literal["", "user", "servo", "bus"]
    """Who stopped: a person (STOP button, API), the servos (alert, overload) or a lost bus."""
    since: float | None


class ReferenceState(Public):
    """The unloaded reference tared force estimates are measured against."""

    run_id: str
    captured_at: float
    q_rad: Vec3
    q_deg: Vec3
    load_warning: str
    """Non-empty when a load seemed to hang when the reference was taken (then tared forces are off)."""
    stale: bool
    """The robot has moved away from the reference's joints, or the calibration changed since:
    set a new reference."""


class EstimatesState(Public):
    """The latest estimate of each kind; ``*_stale`` once the robot moved since its images."""

    joints: Estimate | None
    joints_stale: bool
    force: Estimate | None
    force_stale: bool
    latest: Literal["joints", "force"] | None


class CamerasState(Public):
    count: int
    unavailable: str | None
    calibration_source: str
    registered: bool
    """The camera poses come from a board on the reference fixture (registered to the robot's
    frame); false: nominal poses or poses refined on the rods (the sphere measured to 0.2 to
    0.4 mm instead of 0.02 mm, docs/ik.md)."""
    preview_seq: int
    preview_age_s: float | None


class SimulationState(Public):
    force_n: Vec3
    """The external force on the simulated sphere [N] (what the estimators should find)."""


class ForceBandState(Public):
    force_n: Vec3
    sd_n: Vec3
    """One standard deviation of each component [N]."""


class ForceInformationState(Public):
    """Whether the fused force measures the force (``model.fusion.force_verdict``)."""

    force: bool
    """False where the fused 2-sigma band is wider than the force: show no number, show ``reason``."""
    reason: str


class ServoModelState(Public):
    calibrated: bool
    """The servos' inverse model comes from ``trirod calibrate servos``; false: the datasheet's
    constants, and the currents are not fused."""
    source: str


class ForceSourcesState(Public):
    """The force stream's latest message, reduced (the full one: ``WS /api/force/ws``)."""

    t: float
    """Monotonic time of the servo reading it follows [s]."""
    fused: ForceBandState
    currents: ForceBandState | None
    vision: ForceBandState | None
    sources: list[str]
    """What the fused value used (e.g. ["currents", "vision"])."""
    vision_age_s: float | None
    information: ForceInformationState
    servo_model: ServoModelState


class TeleopState(Public):
    """Teleoperation (``WS /api/teleop``): who holds control and what the force channel does."""

    holder: HolderPublic | None
    """None: nobody holds control (the page's controls move the robot)."""
    state: ControlState
    reason: str
    mapping: MappingPublic | None
    """The holder's."""
    workspace_corners_m: list[Vec3] | None
    """The master's box mapped into the world: 8 corners [m] (None before it first engages)."""
    target_m: Vec3 | None
    passivity: PassivityPublic | None
    stats: TeleopStats | None
    """The holder's link (at most a second old)."""
    sessions: int
    """Sessions connected (the holder and those who watch)."""
    last_session: TeleopStats | None
    """The last master session that ended."""


class StatePublic(Public):
    """Everything the dashboard shows, at one instant."""

    seq: int
    """Grows with every new state."""
    time: float
    """Unix time [s]."""
    mode: Literal["running", "stopped"]
    stop: StopState
    robot: RobotState
    joints: JointsState
    platform: PlatformState
    model: ModelState
    estimates: EstimatesState
    reference: ReferenceState | None
    active_run: RunProgress | None
    cameras: CamerasState
    estimators_unavailable: str | None
    simulation: SimulationState | None
    force_sources: ForceSourcesState | None
    """Vision, currents and their fusion (None until the force stream runs)."""
    teleop: TeleopState | None = None
    """Teleoperation (None: the server has none)."""
    message: str
    """The last event worth telling (a refusal, a fault, a finished run); '' if none."""
