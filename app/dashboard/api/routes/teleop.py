"""``WS /api/teleop``: a haptic master moves the sphere and gets the force to render.

The messages are :mod:`app.contracts.teleop` (schema: docs/teleop_messages.schema.json); the
protocol and a minimal client: docs/teleop.md. The access guard checks Host, Origin and the
token before this runs (the route is one of its ``WRITE_WEBSOCKETS``: a token server needs the
token even to watch).
"""

from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, WebSocket
from pydantic import ValidationError

from app.contracts.teleop import CLIENT_MESSAGE

from ...teleop import Session, TeleopService

router = APIRouter(prefix="/api/teleop", tags=["teleop"])

STATS_PERIOD_S = 1.0
"""Each session gets its link's figures this often [s]."""


@router.websocket("")
async def teleop_websocket(ws: WebSocket) -> None:
    """One teleoperation session: JSON text messages both ways (docs/teleop.md)."""
    await ws.accept()
    service: TeleopService = ws.app.state.teleop
    client = ws.client
    session = service.connect(asyncio.get_running_loop(), f"{client.host}:{client.port}" if client else "unknown")
    sender = asyncio.create_task(_send(ws, service, session))
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            text = message.get("text")
            t_recv = time.monotonic()
            if text is None:
                session.outbox.put(service.error_text("binary messages are not understood: send JSON text"))
                continue
            try:
                msg = CLIENT_MESSAGE.validate_json(text)
            except ValidationError as exc:
                errors = [{"loc": [p if isinstance(p, (str, int)) else str(p) for p in e.get("loc", ())],
                           "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))} for e in exc.errors()]
                detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors)
                session.outbox.put(service.error_text(f"message refused: {detail or 'not a teleop message'}", errors))
                continue
            if msg.type == "sample":
                service.on_sample(session, msg, t_recv)
            else:
                await service.handle(session, msg)
    except RuntimeError:  # the socket went away under a receive
        pass
    finally:
        sender.cancel()
        await service.disconnect(session)


async def _send(ws: WebSocket, service: TeleopService, session: Session) -> None:
    """The session's outbox, in order, and its stats once a second."""
    next_stats = time.monotonic() + STATS_PERIOD_S
    try:
        while True:
            timeout = max(0.0, next_stats - time.monotonic())
            try:
                await asyncio.wait_for(session.outbox.ready.wait(), timeout)
            except asyncio.TimeoutError:
                pass
            while (item := session.outbox.take()) is not None:
                text, is_force, t_recv, force_n = item
                await ws.send_text(text)
                if is_force:
                    session.stats.on_sent(time.monotonic(), t_recv)
                    if force_n is not None:
                        session.force_sent = force_n
            if time.monotonic() >= next_stats:
                next_stats = time.monotonic() + STATS_PERIOD_S
                await ws.send_text(service.stats_text(session))
    except (asyncio.CancelledError, RuntimeError):
        return
    except Exception:  # noqa: BLE001 - a closed socket under a send
        return
