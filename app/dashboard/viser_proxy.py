"""One port for everything: viser's client and WebSocket behind FastAPI at ``/viser/``.

viser's own server listens on a loopback port only (``Settings.viser_port``, 0: any free
port). ``GET /viser/...`` forwards to its HTTP side (the single-file web client);
``WS /viser/`` accepts the browser's ``viser-v*`` subprotocol and pumps messages both ways
to viser's WebSocket, with compression off and no size limit. The view is read-only (its
GUI holds view options only); the access guard (:mod:`app.dashboard.access`) applies to it
as to every route: the server's host names, the page's own origin, and the token (the page's
cookie or a Bearer header) when reads need it.

viser's page itself gets one addition: ``<script src="/static/viser_render.js">`` first in its
``<head>``, before viser's own script, so that it can set the WebGL context's attributes and
space the view's frames on a software renderer (issue 12: see that file).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re

import httpx
import websockets
from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import Response
from websockets.asyncio.client import connect

log = logging.getLogger("trirod.viser_proxy")

_HOP_HEADERS = {"content-encoding", "content-length", "transfer-encoding", "connection"}
_HEAD = re.compile(rb"<head(\s[^>]*)?>", re.IGNORECASE)
RENDER_SCRIPT = b'<script src="/static/viser_render.js"></script>'


def with_render_script(html: bytes) -> bytes:
    """viser's page with :data:`RENDER_SCRIPT` right after its ``<head>`` tag (first of all
    scripts, a classic one: it runs before viser's module). Unchanged if there is no ``<head>``."""
    m = _HEAD.search(html, 0, 8192)
    return html if m is None else html[:m.end()] + RENDER_SCRIPT + html[m.end():]


def make_router() -> APIRouter:
    """Routes that forward to the viser server whose port is ``app.state.viser_port``."""
    router = APIRouter(include_in_schema=False)
    clients: dict[int, httpx.AsyncClient] = {}

    def _port(app) -> int | None:
        return app.state.viser_port

    @router.get("/viser/{path:path}")
    async def viser_http(path: str, request: Request) -> Response:
        port = _port(request.app)
        if port is None:
            return Response("3-D view not running", status_code=503, media_type="text/plain")
        client = clients.get(port)
        if client is None:
            client = clients[port] = httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=10.0)
        try:
            r = await client.get("/" + path, params=dict(request.query_params))
        except httpx.HTTPError as exc:
            return Response(f"3-D view unavailable: {exc}", status_code=503, media_type="text/plain")
        headers = {k: v for k, v in r.headers.items() if k.lower() not in _HOP_HEADERS}
        headers["cache-control"] = "no-cache"
        content = r.content
        if r.status_code == 200 and r.headers.get("content-type", "").startswith("text/html"):
            content = with_render_script(content)
        return Response(content, status_code=r.status_code, headers=headers)

    async def viser_ws(ws: WebSocket) -> None:
        port = _port(ws.app)
        if port is None:
            await ws.close(code=1011, reason="3-D view not running")
            return
        upstream_ws = f"ws://127.0.0.1:{port}/"
        offered = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
        proto = next((p for p in offered if p.startswith("viser-v")), None)
        try:
            up = await connect(
                upstream_ws, subprotocols=[proto] if proto else None, max_size=None, compression=None,
                open_timeout=5.0, ping_interval=None,
            )
        except (OSError, websockets.exceptions.WebSocketException) as exc:
            log.warning("viser upstream unavailable: %s", exc)
            await ws.close(code=1011, reason="3-D view unavailable")
            return
        await ws.accept(subprotocol=proto)

        async def browser_to_viser() -> None:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                if msg.get("bytes") is not None:
                    await up.send(msg["bytes"])
                elif msg.get("text") is not None:
                    await up.send(msg["text"])

        async def viser_to_browser() -> None:
            async for data in up:
                if isinstance(data, bytes):
                    await ws.send_bytes(data)
                else:
                    await ws.send_text(data)

        tasks = [asyncio.create_task(browser_to_viser()), asyncio.create_task(viser_to_browser())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        except (WebSocketDisconnect, websockets.exceptions.ConnectionClosed):
            pass
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(BaseException):
                    await t
            await up.close()
            with contextlib.suppress(Exception):
                await ws.close()

    for path in ("/viser", "/viser/", "/viser/{rest:path}"):
        router.add_api_websocket_route(path, viser_ws)

    async def aclose() -> None:
        for c in clients.values():
            await c.aclose()
        clients.clear()

    router.aclose = aclose  # type: ignore[attr-defined]
    return router
