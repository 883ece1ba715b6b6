"""The force stream for a haptic master: one message per servo reading (100 Hz)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

router = APIRouter(prefix="/api/force", tags=["force"])


@router.websocket("/ws")
async def force_websocket(ws: WebSocket, rate_hz: float = Query(100.0, ge=1.0, le=100.0)) -> None:
    """WebSocket: the fused force on the sphere with its covariance and its sources (vision,
    currents), one JSON text message per servo reading (the control rate, 100 Hz; fewer with
    ``rate_hz``), each timestamped (``t`` monotonic and ``wall_time`` Unix, of the reading).
    The message is :class:`model.fusion.messages.ForceMessage` (schema:
    docs/force_message.schema.json). The access guard applies: with a token, it is needed
    (``Authorization: Bearer`` or the page's cookie) unless the server allows anonymous reads."""
    await ws.accept()
    stream = ws.app.state.force
    q, sub = stream.subscribe(asyncio.get_running_loop(), rate_hz)
    shutdown: asyncio.Event = ws.app.state.shutdown
    try:
        while not shutdown.is_set():
            try:
                text = await asyncio.wait_for(q.get(), 1.0)
            except asyncio.TimeoutError:
                continue  # no reading for a second (the bus is lost): keep the line open
            await ws.send_text(text)
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        stream.unsubscribe(sub)
    await ws.close()
