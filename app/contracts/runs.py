"""An estimation run: one definition for the REST API, the run store and the page."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .common import Public, Vec3
from .estimates import Estimate, EstimationOptions

RunKind = Literal["joints", "force", "position"]
"""An estimation of the joints or of the force, or a vision-corrected positioning of the sphere."""
RunStatus = Literal["queued", "running", "done", "failed", "cancelled"]
FINAL_STATUSES = frozenset({"done", "failed", "cancelled"})
RunPhase = Literal["queued", "move", "settle", "capture", "fit", "finished"]
"""Where a run is: waiting, moving (positioning), waiting for the robot to settle, taking frames,
fitting, finished."""


class RunTimings(Public):
    """Where a run's time went [s] (a tracking run: summed over its estimates)."""

    queued_s: float = 0.0
    settle_s: float = 0.0
    capture_s: float = 0.0
    fit_s: float = 0.0
    total_s: float = 0.0


class PositionStep(Public):
    goal_m: Vec3
    """Where the inverse kinematics was asked to put the centre [m] (the target, then corrected goals)."""
    q_rad: Vec3
    measured_m: Vec3
    """The sphere's centre seen by the cameras after the move [m]."""
    error_m: float
    """|target - measured| [m]."""


class PositionRequest(Public):
    """What a positioning run was asked for (``POST /api/platform/corrected``)."""

    target_m: Vec3
    tolerance_m: float
    max_corrections: int
    force_n: Vec3 | None = None


class PositionOutcome(Public):
    """A vision-corrected positioning: the open-loop move, then corrected goals, each measured."""

    success: bool
    """The measured centre ended within the tolerance of the target."""
    message: str
    target_m: Vec3
    measured_m: Vec3 | None
    """The sphere's centre as the cameras measured it after the last move [m]."""
    error_m: float | None
    """|target - measured| [m]: how far from the target the cameras see the sphere."""
    model_m: Vec3 | None = None
    """The sphere's centre as the model puts it at the joints the run ended at, unloaded [m]
    (what the state's ``platform.position_m`` shows there): not a measurement."""
    model_error_m: float | None = None
    """|target - model| [m]: the model's mismatch, where the cameras measured the sphere on target."""
    open_loop_error_m: float | None
    """|target - measured| after the first (model-only) move [m]."""
    corrections: int
    """Corrective moves after the first."""
    steps: list[PositionStep]


class Run(Public):
    """A run as the API and the store know it (times are Unix seconds)."""

    id: str
    kind: RunKind
    method: str
    options: EstimationOptions
    status: RunStatus
    phase: RunPhase = "queued"
    progress: float = Field(0.0, ge=0.0, le=1.0)
    message: str = ""
    result: Estimate | None = None
    """The estimate (a tracking run: the latest one; kept if the run is cut short)."""
    position: PositionRequest | None = None
    """A positioning run: what it was asked for."""
    position_outcome: PositionOutcome | None = None
    """A positioning run: how it went."""
    iterations: int = 0
    """Estimates made (1 for a single estimate)."""
    rate_hz: float | None = None
    """A tracking run: estimates per second over its last few estimates."""
    timings: RunTimings = Field(default_factory=RunTimings)
    created_at: float
    started_at: float | None = None
    finished_at: float | None = None

    @property
    def final(self) -> bool:
        return self.status in FINAL_STATUSES


class RunProgress(Public):
    """The run being worked on, as the state shows it."""

    id: str
    kind: RunKind
    method: str
    status: RunStatus
    phase: RunPhase
    progress: float
    message: str
    track: bool
    iterations: int
    rate_hz: float | None


class RunCreated(Public):
    id: str
    status: RunStatus


class RunsPublic(Public):
    data: list[Run]
    count: int
