from __future__ import annotations

import asyncio

from fastapi import APIRouter, Body

from app.contracts.commands import StopPublic, StopRequest

from ..deps import CommandsRobotDep, HubDep, MotionDep, RunsDep, TokenDep
from ._common import await_service, errors

router = APIRouter(prefix="/api/stop", tags=["stop"])


@router.post("", response_model=StopPublic, responses=errors(401, 409, 413, 422, 503, e409="a replay: there is no robot"))
async def stop(motion: MotionDep, runs: RunsDep, hub: HubDep, _auth: TokenDep, _robot: CommandsRobotDep,
               body: StopRequest | None = Body(None)) -> StopPublic:
    """Emergency stop: the robot stops at once (torque off on real servos), running
    estimations are cancelled, joint commands are refused until released. A robot never
    refuses it (a lost bus too: the stop is latched here); only a replay, which has no robot,
    answers 409. Like every request that changes
    state it needs the token when the server has one."""
    reason = body.reason if body is not None else "emergency stop (API)"
    fut = await asyncio.to_thread(motion.stop, reason)  # torque off at once: a short bus write
    runs.cancel_all(f"cancelled by the emergency stop ({reason})")
    await await_service(fut)
    return StopPublic(stopped=True, reason=hub.motion.stop_reason or reason)


@router.post("/release", response_model=StopPublic,
             responses=errors(401, 409, 503, e409="the servos cannot be started again (e.g. the bus is still lost)"))
async def release(motion: MotionDep, _auth: TokenDep, _robot: CommandsRobotDep) -> StopPublic:
    """Leave the stopped state (a lost bus is opened again); the robot holds its present position."""
    stopped = await await_service(motion.release())
    return StopPublic(stopped=bool(stopped), reason="")
