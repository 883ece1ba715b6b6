from __future__ import annotations

from fastapi import APIRouter, Request

from app.contracts.commands import HealthPublic
from app.version import package_version

from ...access import AUTHORISED_KEY

from ..deps import HubDep, PreviewsDep, RunsDep, SettingsDep

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=HealthPublic)
async def health(hub: HubDep, previews: PreviewsDep, runs: RunsDep, settings: SettingsDep,
                 request: Request) -> HealthPublic:
    """Liveness, and which parts of the setup are there (internal ports are not advertised).
    Anyone who may reach the server reads it (the page needs it to ask for the token); where
    the data are kept is told only to a caller with the token, or when none is needed."""
    snap = hub.snapshot()
    trusted = not settings.auth_required or bool(request.scope.get(AUTHORISED_KEY))
    cameras = snap.cameras_unavailable or (f"{previews.count} cameras" if previews.source is not None
                                           else previews.unavailable or "not available")
    return HealthPublic(
        status="ok", version=package_version(), setup=request.app.state.setup_description, robot=snap.motion.robot_name,
        cameras=cameras, estimators=runs.estimators_unavailable or "available",
        auth_required=settings.auth_required, read_requires_token=settings.read_requires_token,
        data_dir=str(settings.data_dir) if trusted else None,
        view="at /viser/" if request.app.state.view_running else "disabled",
        replay=None if request.app.state.replay is None else request.app.state.replay.path.name,
    )
