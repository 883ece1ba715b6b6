"""The teleoperation channel's messages (``WS /api/teleop``): one definition of each direction.

A master (a haptic device's driver) or the dashboard page opens the WebSocket, says who it
is (``hello``), may ``take`` control and ``release`` it; the holder streams ``sample`` messages
(handle position, deadman, clutch) at up to 1 kHz and gets a ``force`` message every control
period (the force to render, its band, the passivity observer, the echo of the sample the
period used); every session gets ``status`` on each change of control and ``stats`` about its
own link once a second. JSON Schema of both directions: ``docs/teleop_messages.schema.json``
(:func:`teleop_messages_schema`, tested equal). SI units; the master's frame for its
positions and forces, the robot's world frame for ``target_m``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Union

from pydantic import Field, FiniteFloat, StrictBool, StrictInt, StrictStr, TypeAdapter

from model.teleop import DEFAULT_LEAD_S, MAX_LEAD_S

from .common import Public, Strict, Vec3

SessionRole = Literal["master", "dashboard"]
"""A ``master`` streams handle positions; the ``dashboard`` page holds control without streaming
(no master can then move the robot; the page's own controls work)."""
ControlState = Literal["idle", "engaged", "clutched", "disabled", "silent", "stopped", "refused"]
"""What the holder's control does now: ``engaged`` the robot follows the handle; ``clutched``
the handle moves freely (the target re-centres on release); ``disabled`` the deadman is
released; ``silent`` no sample for more than 0.1 s; ``stopped`` the robot's stop is latched;
``refused`` the robot would not take a stream (a reason says why); ``idle`` nobody streams."""

_Small = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]
_Position = Annotated[list[_Small], Field(min_length=3, max_length=3, description="[x, y, z] [m], within 1 m")]


# --- master -> server ------------------------------------------------------------------------------
class MappingSettings(Strict):
    """How the handle maps onto the sphere (``model.teleop.TeleopMapping``)."""

    scale: Annotated[float, Field(gt=0.0, le=10.0)] = 1.0
    """Sphere metres per handle metre."""
    rotation_vector_rad: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    """The master's frame turned into the robot's world frame (a rotation vector)."""
    force_scale: Annotated[float, Field(ge=0.0, le=100.0)] = 1.0
    """Newtons at the handle per newton on the sphere (0: position only)."""
    force_limit_n: Annotated[float, Field(gt=0.0, le=20.0)] = 3.0
    """Largest force rendered [N] (the device's)."""
    workspace_lo_m: _Position = Field(default_factory=lambda: [-0.05, -0.05, -0.05])
    """The master's reachable box, lower corner, master frame [m] (drawn in the 3-D view)."""
    workspace_hi_m: _Position = Field(default_factory=lambda: [0.05, 0.05, 0.05])
    max_speed_m_s: Annotated[float, Field(gt=0.0, le=0.2)] = 0.08
    """The sphere's target moves at most this fast [m/s]."""
    lead_s: Annotated[float, Field(ge=0.0, le=MAX_LEAD_S)] = DEFAULT_LEAD_S
    """The handle is led by its velocity over this long plus its sample's age [s]: the servos'
    lag (0: no lead beyond the sample's age; docs/teleop.md)."""
    passivity: StrictBool = True
    """The server's guard: the force fades out while the channel produces energy (the observer
    runs either way; the damper is the master's own, at its rate: docs/teleop.md)."""


class HelloMessage(Strict):
    """First message of a session (optional): who it is, and its mapping."""

    type: Literal["hello"]
    name: StrictStr = Field("master", min_length=1, max_length=60)
    role: SessionRole = "master"
    mapping: MappingSettings | None = None


class MappingMessage(Strict):
    """A new mapping (while engaged the target is re-centred: the robot does not jump)."""

    type: Literal["mapping"]
    mapping: MappingSettings


class TakeMessage(Strict):
    """Ask for control. Refused while another session holds it, unless ``take_over`` (an
    explicit decision: the holder is told who took it)."""

    type: Literal["take"]
    take_over: StrictBool = False


class ReleaseMessage(Strict):
    """Give control back (the robot holds where it is)."""

    type: Literal["release"]


class SampleMessage(Strict):
    """The handle now (the holder only; at most 1 kHz is used)."""

    type: Literal["sample"]
    seq: Annotated[StrictInt, Field(ge=0)]
    """Grows by one per sample: a gap is a lost sample."""
    t: FiniteFloat
    """The master's clock [s], echoed back in the force message whose period used it (round trip)."""
    position_m: _Position
    """Handle position, master frame [m]."""
    enable: StrictBool
    """The deadman: False, the robot holds and the force fades out."""
    clutch: StrictBool = False
    """True: the handle moves without moving the robot (re-centring)."""
    rtt_s: Annotated[float, Field(ge=0.0, le=60.0)] | None = None
    """The round trip the master measured last (reported in the session's stats)."""
    work_j: Annotated[float, Field(ge=-100.0, le=100.0, allow_inf_nan=False)] | None = None
    """The work the handle's rendered force did on the handle since the previous sample [J]
    (``sum F . dx`` at the master's rate): the server's passivity observer sums it (without it
    the server assumes the last force it sent)."""


ClientMessage = Annotated[Union[HelloMessage, MappingMessage, TakeMessage, ReleaseMessage, SampleMessage],
                          Field(discriminator="type")]
CLIENT_MESSAGE = TypeAdapter(ClientMessage)
"""Parses one text message of a client (``CLIENT_MESSAGE.validate_json(text)``)."""


# --- server -> master -------------------------------------------------------------------------------
class HolderPublic(Public):
    session: str
    name: str
    role: SessionRole
    since: float
    """Unix time control was taken [s]."""
    address: str
    """The client's address (host:port)."""


class MappingPublic(Public):
    scale: float
    rotation_vector_rad: Vec3
    force_scale: float
    force_limit_n: float
    workspace_lo_m: Vec3
    workspace_hi_m: Vec3
    max_speed_m_s: float
    lead_s: float
    passivity: bool


class TeleopStatus(Public):
    """Sent on connection and on every change of control."""

    type: Literal["status"] = "status"
    session: str
    """This session's id."""
    holder: HolderPublic | None
    you_hold_control: bool
    state: ControlState
    reason: str
    """Why control is not engaged, or what just changed ('' when engaged)."""
    mapping: MappingPublic
    """This session's mapping."""
    sessions: int
    """Sessions connected (the holder and those who watch)."""


class Echo(Public):
    seq: int
    """The sample's ``seq``."""
    t: float
    """The sample's ``t`` (the master's clock): round trip = receipt time - t."""


class InformationPublic(Public):
    force: bool
    """The fused force measures the force (its band is narrower than it): rendered; else zero."""
    reason: str


class PassivityPublic(Public):
    energy_j: float
    """The observer's energy: what the operator put into the channel since taking control [J]
    (>= 0: passive); the sum of the work the master reports (``model.teleop.held_work``)."""
    minimum_j: float
    """Its lowest value so far [J]."""
    generated_j: float
    """Energy the channel produced over the last half second [J] (how far the energy fell)."""
    active: bool
    """``energy_j`` is below ``-threshold_j``: the channel has produced more than it was given."""
    guard: float
    """The server guard's gain on the force (it fades out while the channel is active)."""
    threshold_j: float
    reported: bool
    """The master reports the work of its force (``work_j``): the energy is exact."""


class TeleopForce(Public):
    """One per control period (to the holder; watchers get every tenth)."""

    type: Literal["force"] = "force"
    seq: int
    t: float
    """Server monotonic time of the servo read [s]."""
    wall_time: float | None
    """The same instant as Unix time [s]."""
    echo: Echo | None
    """The latest sample the period used (None before the first)."""
    state: ControlState
    reason: str
    force_n: Vec3
    """The force to render at the handle, master frame [N]: the sphere's fused force scaled,
    faded, the guard's gain applied, saturated at the force limit. The master adds its own
    passivity damper at its rate (docs/teleop.md)."""
    sd_n: Vec3
    """1 sd of each component of the fused force, master frame, scaled [N]."""
    fade: Annotated[float, Field(ge=0.0, le=1.0)]
    """The force's gain now (it fades out over 0.2 s when control stops or information is lost)."""
    information: InformationPublic
    passivity: PassivityPublic
    target_m: Vec3 | None
    """The sphere's target, world frame [m] (None: not engaged since taking control)."""
    q_rad: Vec3
    """The servos' joints read this period [rad]."""
    limited: str
    """Why the target was not reached this period ('' when it was): the safe region's edge,
    the speed bound."""


class Percentiles(Public):
    p50: float | None
    p95: float | None
    max: float | None


class TeleopStats(Public):
    """This session's link, once a second to the holder and when it ends."""

    type: Literal["stats"] = "stats"
    session: str
    duration_s: float
    samples_received: int
    samples_used: int
    """Samples a control period used (at most one a period: the rest were superseded)."""
    samples_lost: int
    """Gaps in ``seq``."""
    sample_interval_ms: Percentiles
    sample_jitter_ms: float | None
    """Standard deviation of the intervals between samples [ms]."""
    residence_ms: Percentiles
    """Server time from a used sample's receipt to its force message leaving [ms]."""
    rtt_ms: Percentiles
    """Round trips the master reported (``rtt_s``) [ms]."""
    period_ms: Percentiles
    """Intervals between the force messages of this session [ms] (the control period's jitter)."""
    force_messages_sent: int
    force_messages_dropped: int
    """Not sent: the client read too slowly (it gets the newest)."""
    silent_episodes: int
    """Times the master went silent for more than 0.1 s while holding control."""
    passivity_minimum_j: float


class TeleopError(Public):
    """A message refused (invalid, or not allowed now): nothing changed."""

    type: Literal["error"] = "error"
    detail: str
    errors: list[dict[str, Any]] = Field(default_factory=list)


ServerMessage = Annotated[Union[TeleopStatus, TeleopForce, TeleopStats, TeleopError], Field(discriminator="type")]


def teleop_messages_schema() -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of both directions (``docs/teleop_messages.schema.json``)."""
    client = TypeAdapter(ClientMessage).json_schema(ref_template="#/$defs/{model}")
    server = TypeAdapter(ServerMessage).json_schema(ref_template="#/$defs/{model}")
    defs = {**client.pop("$defs", {}), **server.pop("$defs", {})}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://trirod.example/schemas/teleop-messages.json",
        "title": "TriRod teleoperation messages (WS /api/teleop)",
        "description": "client: what a master or the page sends; server: what the server sends.",
        "$defs": {**defs, "ClientMessage": client, "ServerMessage": server},
        "oneOf": [{"$ref": "#/$defs/ClientMessage"}, {"$ref": "#/$defs/ServerMessage"}],
    }
