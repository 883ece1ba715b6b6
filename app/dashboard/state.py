"""The one place that fills the public state contract from the hub's parts."""

from __future__ import annotations

import math
import time

import numpy as np

from app.contracts.common import deg, vec
from app.contracts.state import (
    CamerasState,
    EstimatesState,
    ForceBandState,
    ForceInformationState,
    ForceSourcesState,
    JointsState,
    ModelState,
    PlatformState,
    ReferenceState,
    RobotState,
    ServoModelState,
    SimulationState,
    SphereMeasuredState,
    StatePublic,
    StopState,
    TeleopState,
)

from .parts import GOAL_TOLERANCE, EstimateView, SphereView


def _stale(view: EstimateView | None, q_present: np.ndarray) -> bool:
    return view is not None and bool(np.max(np.abs(np.asarray(q_present) - view.q_at_capture)) > GOAL_TOLERANCE)


def public_state(snap) -> StatePublic:
    """:class:`StatePublic` of a :class:`~app.dashboard.hub.Snapshot` (validated)."""
    m, runs, setup, frames = snap.motion, snap.runs, snap.setup, snap.frames
    model = m.model
    safety = model.safety
    band = np.asarray(m.safe_band)
    ref = runs.reference
    now_mono = time.monotonic()
    return StatePublic(
        seq=snap.seq,
        time=snap.time,
        mode="stopped" if m.stopped else "running",
        stop=StopState(active=m.stopped, reason=m.stop_reason, source=m.stop_source, since=m.stop_since),
        robot=RobotState(name=m.robot_name, simulated=m.simulated, connected=m.connected, fault=m.fault,
                         calibrated=setup.calibrated),
        joints=JointsState(
            commanded_rad=vec(m.q_goal), commanded_deg=deg(m.q_goal),
            setpoint_rad=vec(m.q_setpoint), setpoint_deg=deg(m.q_setpoint),
            present_rad=vec(m.q_present), present_deg=deg(m.q_present),
            moving=m.moving, stale=m.stale,
            read_age_s=round(max(0.0, now_mono - m.read_monotonic), 4),  # each response: Hub.state_json
            safe_band_rad=[vec(b) for b in band], safe_band_deg=[deg(b) for b in band],
        ),
        platform=PlatformState(position_m=vec(model.platform_position), rotation_vector_rad=vec(model.rotation_vector),
                               measured=_measured(runs.sphere, m, setup.version)),
        model=ModelState(
            converged=model.converged, message=model.message,
            max_stress_pa=None if not math.isfinite(safety.max_stress) else safety.max_stress,
            safe_stress_pa=safety.stress_limit, stable=safety.stable, stability_reason=safety.stability_reason,
            safe=safety.safe and safety.stable is True,
        ),
        estimates=EstimatesState(
            joints=None if runs.joints is None else runs.joints.record,
            joints_stale=_stale(runs.joints, m.q_present),
            force=None if runs.force is None else runs.force.record,
            force_stale=_stale(runs.force, m.q_present),
            latest=runs.latest,
        ),
        reference=None if ref is None else ReferenceState(
            run_id=ref.run_id, captured_at=ref.captured_at, q_rad=vec(ref.q), q_deg=deg(ref.q),
            load_warning=ref.load_warning,
            stale=bool(np.max(np.abs(np.asarray(m.q_present) - ref.q_at_capture)) > GOAL_TOLERANCE)
            or ref.setup_version != setup.version,
        ),
        active_run=runs.active,
        cameras=CamerasState(
            count=snap.camera_count, unavailable=snap.cameras_unavailable,
            calibration_source=setup.calibration_source, registered=setup.cameras_registered,
            preview_seq=0 if frames is None else frames.seq,
            preview_age_s=None if frames is None else round(max(0.0, time.time() - frames.time), 4),
        ),
        estimators_unavailable=runs.estimators_unavailable,
        simulation=None if m.sim_force is None else SimulationState(force_n=vec(m.sim_force)),
        force_sources=None if snap.fusion is None else _sources(snap.fusion.message),
        teleop=None if snap.teleop is None else _teleop(snap.teleop),
        message=max((m.message_time, m.message), (runs.message_time, runs.message))[1],
    )


def _measured(view: SphereView | None, motion, setup_version: int) -> SphereMeasuredState | None:
    """The cameras' measurement beside the model's position at the present joints, and their difference."""
    if view is None:
        return None
    stale = bool(np.max(np.abs(np.asarray(motion.q_present) - view.q_at_capture)) > GOAL_TOLERANCE) \
        or view.setup_version != setup_version
    diff = None if stale or not motion.model.converged else \
        np.asarray(motion.model.platform_position) - np.asarray(view.position)
    return SphereMeasuredState(
        position_m=vec(view.position), captured_at=view.captured_at, run_id=view.run_id,
        target_m=vec(view.target), q_rad=vec(view.q_at_capture), stale=stale,
        model_minus_measured_m=vec(diff), model_distance_m=None if diff is None else float(np.linalg.norm(diff)))


def _band(band) -> ForceBandState | None:
    return None if band is None else ForceBandState(force_n=vec(band.force), sd_n=vec(band.sd))


def _sources(msg) -> ForceSourcesState:
    return ForceSourcesState(t=float(msg.t), fused=_band(msg.fused), currents=_band(msg.currents),
                             vision=None if msg.vision is None else _band(msg.vision.band),
                             sources=list(msg.sources), vision_age_s=msg.vision_age_s,
                             information=ForceInformationState(**msg.information.to_dict()),
                             servo_model=ServoModelState(**msg.servo_model.to_dict()))


def _teleop(part) -> TeleopState:
    return TeleopState(
        holder=part.holder, state=part.state, reason=part.reason, mapping=part.mapping,
        workspace_corners_m=None if part.workspace_corners is None else [vec(c) for c in part.workspace_corners],
        target_m=vec(part.target), passivity=part.passivity, stats=part.stats, sessions=part.sessions,
        last_session=part.last_session,
    )
