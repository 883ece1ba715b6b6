from __future__ import annotations

import asyncio
import math

import numpy as np
from fastapi import APIRouter, status

from app.contracts.commands import PlatformAccepted, PlatformCommand, PositionCreate
from app.contracts.runs import RunCreated

from ...motion import Refused
from ...platform import plan_platform_move
from ..deps import CommandsRobotDep, HubDep, MotionDep, RunsDep, TokenDep
from ._common import await_service, errors, refused_to_http

router = APIRouter(prefix="/api/platform", tags=["platform"])


@router.put("", response_model=PlatformAccepted,
            responses=errors(401, 409, 413, 422, 503,
                             e409="refused: outside the workspace or the safe region (the nearest safe point is "
                                  "named), stopped, bus lost"))
async def put_platform(body: PlatformCommand, motion: MotionDep, hub: HubDep, _auth: TokenDep,
                       _robot: CommandsRobotDep) -> PlatformAccepted:
    """Move the sphere's centre to a point (inverse kinematics of the nominal model): by default
    along the straight line, every 0.5 mm step checked inside the safe region. The same joint
    path check as ``PUT /api/joints`` guards every waypoint; a refusal leaves the robot where it is."""
    q_present = np.array(hub.motion.q_present)
    try:
        plan = await asyncio.to_thread(plan_platform_move, hub.setup.config, q_present, np.asarray(body.target_m),
                                       line=body.path == "line", force=body.force_n)
    except Refused as exc:
        raise refused_to_http(exc) from None
    q = await await_service(motion.follow_path(plan.waypoints))
    return PlatformAccepted(target_m=list(body.target_m), q_rad=[float(x) for x in q],
                            q_deg=[math.degrees(float(x)) for x in q], waypoints=int(len(plan.waypoints)),
                            model_position_m=[float(x) for x in plan.model_position])


@router.post("/corrected", response_model=RunCreated, status_code=status.HTTP_201_CREATED,
             responses=errors(401, 409, 413, 422, 429, 503, e409="a replay cannot command a robot",
                              e503="no cameras"))
def corrected(body: PositionCreate, runs: RunsDep, _auth: TokenDep, _robot: CommandsRobotDep) -> RunCreated:
    """Put the real sphere at a point with the cameras closing the loop: an open-loop move by the
    model's inverse kinematics, then moves with the goal corrected by the error the cameras
    measure (the sphere's outline), until within ``tolerance_m`` or ``max_corrections``. A run:
    follow it with GET /api/estimations/{id} (``position_outcome``: every step, the final error)."""
    try:
        run = runs.submit_position(body)
    except Refused as exc:
        raise refused_to_http(exc) from None
    return RunCreated(id=run.id, status=run.status)
