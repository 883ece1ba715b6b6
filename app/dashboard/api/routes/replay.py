"""``/api/replay``: the clock of a replayed recording (``trirod replay FILE``)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request

from app.contracts.recordings import ReplayControl, ReplayPublic

from ..deps import TokenDep
from ._common import errors

router = APIRouter(prefix="/api/replay", tags=["replay"])


def _replay(request: Request):
    replay = request.app.state.replay
    if replay is None:
        raise HTTPException(status_code=404, detail="this server is not a replay (trirod replay FILE serves one)")
    return replay


@router.get("", response_model=ReplayPublic, responses=errors(404))
def get_replay(request: Request) -> ReplayPublic:
    """Where the replay stands: position, speed, playing or paused, the recording's length."""
    return _replay(request).status()


@router.put("", response_model=ReplayPublic, responses=errors(401, 404, 413, 422))
def control_replay(body: ReplayControl, request: Request, _auth: TokenDep) -> ReplayPublic:
    """Play or pause, seek (``position_s`` from the start), change the speed (0.1 to 10): the
    servos and cameras of the dashboard follow the recording's clock."""
    replay = _replay(request)
    return replay.control(playing=body.playing, speed=body.speed, position_s=body.position_s)
