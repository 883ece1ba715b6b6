"""An estimate and the options of an estimation run: one definition each.

:class:`Estimate` is what every estimator's answer becomes wherever it leaves the process:
the CLI's ``--json``, a run's result in the REST API and the run store, the state's latest
estimates. :class:`EstimationOptions` is what a run may be asked for; the runs service and
the run store take it as it is.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import Field, FiniteFloat, model_validator

from model.estimation import DEFAULT_METHOD, METHODS

from .common import Public, Strict, Vec3, deg, finite_or_none, vec

Kind = Literal["joints", "force"]
MethodName = Literal[tuple(METHODS)]  # type: ignore[valid-type]
Matrix3 = Annotated[list[Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]],
                    Field(min_length=3, max_length=3)]
TRACK_MAX_S = 3600.0


class EstimationOptions(Strict):
    """What an estimation run may be asked for (every field optional; SI units)."""

    track: bool = Field(False, description="repeat at camera rate until cancelled or duration_s (live tracking)")
    duration_s: float | None = Field(None, gt=0, le=TRACK_MAX_S,
                                     description="a tracking run (track: true) ends after this [s]")
    q_rad: Vec3 | None = Field(None, description="joints [rad]: the starting guess (joints) or the joints to "
                                                 "assume (untared force only); default: the present joints")
    set_reference: bool = Field(False, description="joints: make this estimate the unloaded reference that tared "
                                                   "force estimates are measured against (the robot must be unloaded)")
    tare: bool = Field(True, description="force: relative to the unloaded reference at its joints (cancels the "
                                         "model's static mismatch); false: absolute, marked unreliable")
    z_only: bool = Field(False, description="force: estimate fz alone (the paper)")
    free_joints: bool = Field(False, description="force: estimate the joints together with the force (geom-lm)")
    joints_from: Literal["present", "estimate"] = Field(
        "present", description="untared force: assume the present joints, or the latest joints estimate")

    model_config = {**Strict.model_config, "json_schema_extra": {
        # what the validators below enforce, in the schema too (absent fields are "not given")
        "if": {"required": ["duration_s"], "properties": {"duration_s": {"type": "number"}}},
        "then": {"required": ["track"], "properties": {"track": {"const": True}}},
    }}

    @model_validator(mode="after")
    def _consistent(self) -> EstimationOptions:
        if self.duration_s is not None and not self.track:
            raise ValueError("duration_s: only for a tracking run (track: true)")
        return self

    def joints_rad(self) -> np.ndarray | None:
        """The joints given in q_rad [rad], or None."""
        return None if self.q_rad is None else np.asarray(self.q_rad, dtype=float)

    def check_kind(self, kind: str) -> None:
        """Raise ValueError for options that do not apply to ``kind``."""
        given = self.model_fields_set
        wrong = set({"joints": _FORCE_ONLY, "force": _JOINTS_ONLY}[kind])
        bad = sorted(given & wrong)
        if bad:
            raise ValueError(f"options.{bad[0]}: not an option of a {kind} estimation")
        if kind == "force" and self.tare and self.q_rad is not None:
            raise ValueError("options.q_rad: a tared force is estimated at the reference's joints; "
                             "give joints only with tare: false")


_JOINTS_ONLY = ("set_reference",)
_FORCE_ONLY = ("tare", "z_only", "free_joints", "joints_from")


class EstimationCreate(Strict):
    """``POST /api/estimations``."""

    model_config = {**Strict.model_config, "json_schema_extra": {"allOf": [
        {"if": {"properties": {"kind": {"const": "joints"}}},
         "then": {"properties": {"options": {"not": {"anyOf": [{"required": [k]} for k in _FORCE_ONLY]}}}}},
        {"if": {"properties": {"kind": {"const": "force"}}},
         "then": {"properties": {"options": {"allOf": [
             {"not": {"anyOf": [{"required": [k]} for k in _JOINTS_ONLY]}},
             {"if": {"required": ["tare"], "properties": {"tare": {"const": False}}},
              "else": {"properties": {"q_rad": {"type": "null"}}}}]}}}},
    ]}}

    kind: Kind
    method: MethodName | None = Field(None, description=f"estimator method; default {DEFAULT_METHOD!r}")
    options: EstimationOptions = Field(default_factory=EstimationOptions)

    @model_validator(mode="after")
    def _options_fit_the_kind(self) -> EstimationCreate:
        self.options.check_kind(self.kind)
        return self


class SearchInfo(Public):
    """Whether and how the global stage (the whole joint box, no prior) ran for a joints estimate."""

    ran: bool
    candidates_deg: list[Vec3] = Field(default_factory=list)
    """The table's best starting points [deg]."""
    local_fits: int = 0
    table_build_s: float | None = None


class Estimate(Public):
    """One estimate of the joints or of the force on the sphere (SI units)."""

    kind: Kind
    method: str
    converged: bool
    reliable: bool
    """False when a check failed or the model cannot support the value (``reasons`` say why)."""
    message: str
    """``"; ".join(reasons)``, or "ok"."""
    reasons: list[str] = Field(default_factory=list)
    notes: list[str] = Field(default_factory=list)
    """What the images lacked that the estimate did without (e.g. "camera 'right': rod 2 hidden
    from 35 to 60 % of its length"): the estimate uses the rest."""
    q_rad: Vec3
    """Estimated (joints, or force with free joints) or assumed joints [rad]."""
    q_deg: Vec3
    q_std_rad: Vec3 | None = None
    """One standard deviation of each estimated joint [rad] (None: not estimated or no covariance)."""
    q_std_deg: Vec3 | None = None
    q_covariance_rad2: Matrix3 | None = None
    force_n: Vec3 | None = None
    """External force on the sphere's centre [N] (force estimates)."""
    force_norm_n: float | None = None
    force_std_n: Vec3 | None = None
    force_covariance_n2: Matrix3 | None = None
    z_only: bool = False
    tared: bool = False
    """Measured relative to an unloaded reference (see ``reference_run_id``)."""
    rms_px: float | None = None
    n_solves: int = 0
    time_s: float
    """Estimator time [s]."""
    run_id: str | None = None
    """The dashboard run that made it (None from the CLI)."""
    captured_at: float | None = None
    """Unix time [s] of the images (None from the CLI)."""
    reference_run_id: str | None = None
    """The unloaded reference a tared force was measured against."""
    search: SearchInfo | None = None
    """Joints: the global stage, when it was tried."""
    tracking: str | None = None
    """A tracked frame: joints, where its fit started ('measured': the servos' joints at the
    capture plus the last offset of vision from them, 'predicted', 'last', 'hint' or 'global');
    a tared force, what estimated it ('photometric': refined from the last estimate alone;
    'full': every stage and check)."""

    @classmethod
    def from_joints(cls, est, **context) -> Estimate:
        """From a :class:`model.estimation.JointEstimate`."""
        std = est.std
        s = est.details.get("search") if isinstance(est.details, dict) else None
        search = None if s is None else SearchInfo(
            ran=bool(s.get("ran")), candidates_deg=[list(map(float, c)) for c in s.get("candidates_deg", [])],
            local_fits=int(s.get("refined", 0)), table_build_s=finite_or_none(s.get("table_build_s")))
        return cls(
            kind="joints", method=est.method, converged=bool(est.converged), reliable=bool(est.reliable),
            message=est.message, reasons=list(est.reasons), notes=list(est.notes), q_rad=vec(est.q), q_deg=deg(est.q), q_std_rad=vec(std),
            q_std_deg=deg(std), q_covariance_rad2=_matrix(est.covariance), rms_px=finite_or_none(est.rms_px),
            n_solves=int(est.n_solves), time_s=float(est.time_s), search=search,
            tracking=_tracking(est), **context,
        )

    @classmethod
    def from_force(cls, est, *, z_only: bool, **context) -> Estimate:
        """From a :class:`model.estimation.ForceEstimate`. An untared (absolute) force is never
        reliable: it carries the model's whole static mismatch (:func:`untared_reason`)."""
        std = est.std
        cov6 = est.details.get("covariance_6") if isinstance(est.details, dict) else None
        q_std = None if cov6 is None else np.sqrt(np.diag(np.asarray(cov6)[:3, :3]))
        force = np.asarray(est.force, dtype=float)
        reasons = list(est.reasons)
        if not est.tared:
            reasons.insert(0, untared_reason(float(np.linalg.norm(force))))
        return cls(
            kind="force", method=est.method, converged=bool(est.converged),
            reliable=bool(est.reliable) and bool(est.tared), reasons=reasons, notes=list(est.notes),
            message="; ".join(reasons) or "ok", q_rad=vec(est.q), q_deg=deg(est.q),
            q_std_rad=vec(q_std), q_std_deg=deg(q_std), force_n=vec(force),
            force_norm_n=float(np.linalg.norm(force)), force_std_n=vec(std),
            force_covariance_n2=_matrix(est.covariance), z_only=bool(z_only), tared=bool(est.tared),
            rms_px=finite_or_none(est.rms_px), n_solves=int(est.n_solves), time_s=float(est.time_s),
            tracking=_tracking(est), **context,
        )

    def q(self) -> np.ndarray:
        return np.asarray(self.q_rad, dtype=float)

    def force(self) -> np.ndarray | None:
        return None if self.force_n is None else np.asarray(self.force_n, dtype=float)


def _tracking(est) -> str | None:
    t = est.details.get("tracking") if isinstance(est.details, dict) else None
    return None if t is None else str(t)


def _matrix(c) -> list[list[float]] | None:
    if c is None:
        return None
    a = np.asarray(c, dtype=float)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        return None
    return [[float(x) for x in row] for row in a]


class MethodsPublic(Public):
    """Estimator methods per kind (the first is the default)."""

    joints: list[str]
    force: list[str]
    unavailable: str | None


class ForcePoint(Public):
    captured_at: float
    force_n: Vec3
    force_std_n: Vec3


class ForceHistoryPublic(Public):
    """The recent reliable force estimates, oldest first (the page's plot after a reload)."""

    data: list[ForcePoint]
    count: int


def untared_reason(force_norm: float) -> str:
    """Why an absolute (untared) force is not reliable: one wording for every caller."""
    return (f"absolute (untared) force {force_norm:.3f} N carries the model's whole static mismatch "
            "(joint offsets, stiffness, attachment points: tenths of a newton to newtons): measure it against "
            "images of the unloaded robot at the same joints (the dashboard's unloaded reference, the CLI's "
            "--reference-images)")


__all__ = ["Estimate", "EstimationCreate", "EstimationOptions", "ForceHistoryPublic", "ForcePoint", "Kind", "SearchInfo",
           "MethodsPublic", "TRACK_MAX_S",
           "untared_reason"]
