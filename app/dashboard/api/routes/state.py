"""The state: one typed contract (:class:`StatePublic`), sent by GET, SSE and WebSocket alike."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Header, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import Response, StreamingResponse

from app.contracts.state import StatePublic

from ..deps import HubDep
from ._common import errors

router = APIRouter(prefix="/api/state", tags=["state"])

RATE = Query(30.0, ge=1.0, le=100.0, description="messages per second")
ON_CHANGE = Query(False, description="send only new states (and one a second as a heartbeat)")


@router.get("", response_model=StatePublic)
async def get_state(hub: HubDep) -> Response:
    """Commanded, setpoint and present joints, the platform pose, the model's stress and safety,
    the latest estimates (stale once the robot moved), the unloaded reference, the active run,
    faults and the stop. The body is the :class:`StatePublic` of the latest snapshot, encoded once."""
    return Response(hub.state_json()[1], media_type="application/json")


@router.get(
    "/stream",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {
                         "schema": {"type": "string", "description": "an endless text/event-stream: `retry:`, then "
                                    "events `id: <seq>`, `event: state`, `data: <StatePublic as JSON>`"},
                         "example": 'retry: 1000\n\nid: 42\nevent: state\ndata: {"seq": 42, ...}\n\n'}},
                     "description": "server-sent events `state`, each `data:` a StatePublic (schema "
                                    "#/components/schemas/StatePublic; also /asyncapi.json), with `id:` its seq"},
               **errors(422)},
)
async def stream_state(
    hub: HubDep,
    request: Request,
    rate_hz: float = RATE,
    on_change: bool = ON_CHANGE,
    limit: int | None = Query(None, ge=1, le=1_000_000, description="stop after this many events"),
    last_event_id: str | None = Header(None, description="resume: only states newer than this seq"),
) -> StreamingResponse:
    """Server-sent events: the state (as GET /api/state) at ``rate_hz``. Each event carries
    ``id: <seq>``; a client that reconnects with ``Last-Event-ID`` gets only newer states
    (EventSource does this by itself). The same stream as a WebSocket: ``WS /api/state/ws``
    (same query parameters; one text message per state)."""
    period = 1.0 / rate_hz
    shutdown: asyncio.Event = request.app.state.shutdown
    try:
        resume = int(last_event_id) if last_event_id is not None else -1
    except ValueError:
        resume = -1

    async def events():
        last_seq, sent = resume, 0
        loop = asyncio.get_running_loop()
        next_t, last_sent = loop.time(), -1e9
        yield b"retry: 1000\n\n"
        while not shutdown.is_set():
            snap = hub.snapshot()
            now = loop.time()
            new = snap.seq > last_seq
            if new or not on_change or now - last_sent >= 1.0:
                last_seq, last_sent = max(last_seq, snap.seq), now
                yield b"id: %d\nevent: state\ndata: %s\n\n" % (snap.seq, snap.json_at(hub.read_age_s()))
                sent += 1
                if limit is not None and sent >= limit:
                    return
            if await request.is_disconnected():
                return
            next_t = max(next_t + period, loop.time())
            await asyncio.sleep(next_t - loop.time())

    return StreamingResponse(events(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})


@router.websocket("/ws")
async def state_websocket(ws: WebSocket, rate_hz: float = RATE, on_change: bool = ON_CHANGE) -> None:
    """WebSocket: one text message per state (a StatePublic, as GET /api/state) at ``rate_hz``;
    ``on_change``: only new states, plus one a second. Read-only, so no token is needed."""
    await ws.accept()
    hub = ws.app.state.hub
    shutdown: asyncio.Event = ws.app.state.shutdown
    loop = asyncio.get_running_loop()
    period = 1.0 / rate_hz
    next_t = loop.time()
    last_seq, last_sent = -1, -1e9
    try:
        while not shutdown.is_set():
            snap = hub.snapshot()
            now = loop.time()
            if not on_change or snap.seq != last_seq or now - last_sent >= 1.0:
                last_seq, last_sent = snap.seq, now
                await ws.send_text(snap.json_at(hub.read_age_s()).decode())
            next_t = max(next_t + period, loop.time())
            await asyncio.sleep(next_t - loop.time())
    except (WebSocketDisconnect, RuntimeError):
        return
    await ws.close()
