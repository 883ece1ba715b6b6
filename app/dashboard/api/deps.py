"""Shared dependencies as ``Annotated`` aliases: the services, the store, the settings, the token."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..access import AccessRule
from ..hub import Hub
from ..motion import MotionService
from ..previews import PreviewService
from ..runs import RunService
from ..settings import Settings
from ..store import RunStore

_bearer = HTTPBearer(auto_error=False, description="the server's token (trirod serve --token); "
                                                   "needed off loopback for requests that move the robot "
                                                   "or change state")


async def get_hub(request: Request) -> Hub:
    return request.app.state.hub


async def get_motion(request: Request) -> MotionService:
    return request.app.state.motion


async def get_previews(request: Request) -> PreviewService:
    return request.app.state.previews


async def get_runs(request: Request) -> RunService:
    return request.app.state.runs


async def get_store(request: Request) -> RunStore:
    return request.app.state.store


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_access(request: Request) -> AccessRule:
    return request.app.state.access


async def require_token(request: Request,
                        _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """Requests that move the robot or change state carry ``Authorization: Bearer TOKEN``
    (or the ``trirod_token`` cookie the dashboard page sets) when the server has a token.
    The access guard (:mod:`app.dashboard.access`) refuses them before they get here; this
    dependency names the scheme in the OpenAPI and applies the same rule again."""
    rule: AccessRule = request.app.state.access
    if not rule.authorised(request.headers):
        raise HTTPException(
            status_code=401,
            detail="this request moves the robot or changes state: send Authorization: Bearer <token>",
            headers={"WWW-Authenticate": "Bearer"},
        )


async def refuse_in_replay(request: Request) -> None:
    """The routes that command the robot answer 409 in a replay (``trirod replay``): there
    the servos are a file."""
    if request.app.state.replay is not None:
        from ..replay import REPLAY_REFUSAL

        raise HTTPException(status_code=409, detail=REPLAY_REFUSAL)


HubDep = Annotated[Hub, Depends(get_hub)]
MotionDep = Annotated[MotionService, Depends(get_motion)]
PreviewsDep = Annotated[PreviewService, Depends(get_previews)]
RunsDep = Annotated[RunService, Depends(get_runs)]
StoreDep = Annotated[RunStore, Depends(get_store)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
TokenDep = Annotated[None, Depends(require_token)]
AccessDep = Annotated[AccessRule, Depends(get_access)]
CommandsRobotDep = Annotated[None, Depends(refuse_in_replay)]
"""A route that commands the robot (moves it, stops it, loads it): 409 in a replay."""
