"""Who may reach the dashboard: the one access rule of every route, stream and the 3-D view.

Three checks on every HTTP request and WebSocket handshake, in one ASGI middleware so that no
route, stream or proxy can be left out:

1. **Host.** The name in the ``Host`` header must be one this server serves (loopback names on
   loopback; the bound address, this machine's names and ``--allowed-host`` names otherwise).
   A page on any web site can make a browser reach 127.0.0.1 by DNS rebinding; its requests
   then carry the attacker's name, and are refused here.
2. **Origin.** A browser request that can change state (any method but GET, HEAD, OPTIONS) and
   every WebSocket handshake (browsers apply no CORS to WebSockets) must come from this
   server's own origin or one allowed by ``--cors-origin``. A cross-site "simple" POST (no
   preflight) carries the other site's ``Origin`` and is refused. Requests without ``Origin``
   (curl, Python clients) are not browsers' cross-site requests and pass.
3. **Token.** When the server has a token, state-changing requests and state-changing
   WebSockets need it; reads need it too unless ``--allow-anonymous-read``. The token comes in
   ``Authorization: Bearer TOKEN`` or in the ``trirod_token`` cookie the page sets, the same
   two ways everywhere (REST, the state and force WebSockets, the 3-D view). The page, its
   static files, ``/docs``, ``/openapi.json`` and ``/api/health`` (liveness) stay readable, so
   a browser can load the page that asks for the token.

Refusals carry the API's one error body (HTTP 400 host, 403 origin, 401 token) or close the
WebSocket handshake (HTTP 403) with the reason; nothing behind the guard runs.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from urllib.parse import unquote, urlsplit

from starlette.types import ASGIApp, Receive, Scope, Send

from .settings import Settings, is_loopback

TOKEN_COOKIE = "trirod_token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
PUBLIC_PATHS = ("/", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json", "/asyncapi.json",
                "/api/health", "/favicon.ico")
"""Paths anyone who may reach the server can read: the page and the API's description (no state)."""
PUBLIC_PREFIXES = ("/static/", "/static-offline-docs/")
WRITE_WEBSOCKETS = ("/api/teleop",)
"""WebSockets over which a client commands the robot (the rest only read)."""
AUTHORISED_KEY = "trirod.authorised"
"""Scope key the guard sets: True when the request carried the token (or none is needed)."""


def token_matches(expected: str | None, given: str) -> bool:
    """The one token comparison (constant time); True when the server has no token."""
    if expected is None:
        return True
    return bool(given) and hmac.compare_digest(given.encode(), expected.encode())


def presented_token(headers: Mapping[str, str]) -> str:
    """The token a request carries: ``Authorization: Bearer ...``, else the page's cookie."""
    auth = headers.get("authorization", "")
    scheme, _, value = auth.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    raw = headers.get("cookie", "")
    if raw:
        try:
            jar = SimpleCookie()
            jar.load(raw)
        except CookieError:
            return ""
        morsel = jar.get(TOKEN_COOKIE)
        if morsel is not None:
            return unquote(morsel.value)
    return ""


def split_host(value: str) -> tuple[str, int | None]:
    """``Host`` header value -> (lower-case name without brackets, port or None); ('', None)
    if it cannot be read."""
    value = value.strip().lower()
    if not value:
        return "", None
    try:
        parts = urlsplit("//" + value)
        name, port = parts.hostname or "", parts.port
    except ValueError:
        return "", None
    if parts.username is not None or parts.path or parts.query:
        return "", None
    return name, port


def machine_names() -> set[str]:
    """This machine's host names and addresses, for a server bound to every interface."""
    names = {socket.gethostname().lower(), socket.getfqdn().lower()}
    names |= {f"{n}.local" for n in list(names) if n and "." not in n}
    for name in list(names):
        try:
            for info in socket.getaddrinfo(name, None):
                names.add(str(info[4][0]).lower())
        except OSError:
            pass
    try:  # the address of the interface that routes outwards (no packet is sent)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))
            names.add(s.getsockname()[0])
    except OSError:
        pass
    return {n for n in names if n}


@dataclass(frozen=True)
class AccessRule:
    """What the guard allows, worked out once from :class:`Settings`."""

    hosts: frozenset[str]
    """Host names (lower case, IPv6 without brackets) the server answers to."""
    origins: frozenset[str]
    """Origins allowed besides the server's own (``--cors-origin``)."""
    token: str | None
    anonymous_read: bool

    @classmethod
    def from_settings(cls, settings: Settings) -> AccessRule:
        hosts = {h.lower().strip("[]") for h in settings.allowed_hosts}
        hosts.update(LOOPBACK_NAMES)  # a browser on the server's own machine may always use these
        bound = settings.host.lower().strip("[]")
        if not is_loopback(bound):
            if bound in ("0.0.0.0", "::", ""):
                hosts |= machine_names()
            else:
                hosts.add(bound)
                try:
                    hosts.add(socket.gethostbyaddr(bound)[0].lower())
                except OSError:
                    pass
        origins = frozenset(o.rstrip("/").lower() for o in settings.cors_origins)
        return cls(frozenset(hosts), origins, settings.token, settings.anonymous_read)

    # -- the three checks (pure: headers in, a reason or None out) --------------------------
    def host_refusal(self, headers: Mapping[str, str]) -> str | None:
        name, _ = split_host(headers.get("host", ""))
        if name in self.hosts:
            return None
        shown = headers.get("host", "")[:100] or "(none)"
        return (f"host {shown!r} is not served here (a guard against DNS rebinding); open the dashboard "
                f"by one of its names ({', '.join(sorted(self.hosts)[:6])}) or start it with --allowed-host NAME")

    def origin_refusal(self, headers: Mapping[str, str], *, changes_state: bool, websocket: bool) -> str | None:
        if not (changes_state or websocket):
            return None
        origin = headers.get("origin")
        if origin is None:
            if changes_state and headers.get("sec-fetch-site", "") == "cross-site":
                return "a cross-site request may not change the robot's state"
            return None
        if same_origin(origin, headers.get("host", "")) or origin.rstrip("/").lower() in self.origins:
            return None
        what = "a WebSocket" if websocket else "a request that changes state"
        return (f"{what} from the page of another origin ({origin[:100]!r}) is refused; allow that origin "
                "with --cors-origin if it is yours")

    def needs_token(self, path: str, *, changes_state: bool) -> bool:
        if self.token is None:
            return False
        if changes_state:
            return True
        if path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES):
            return False
        return not self.anonymous_read

    def authorised(self, headers: Mapping[str, str]) -> bool:
        return token_matches(self.token, presented_token(headers))


def same_origin(origin: str, host_header: str) -> bool:
    """True when ``origin`` (scheme://host[:port]) names the host and port the request was sent
    to. A ``Host`` without a port (a proxy on the scheme's default port) matches an origin
    without one."""
    try:
        o = urlsplit(origin.strip().lower())
        if o.scheme not in ("http", "https") or not o.hostname:
            return False
        o_port = o.port
    except ValueError:
        return False
    name, port = split_host(host_header)
    if o.hostname != name:
        return False
    if port is None:
        return o_port is None
    return (o_port or (443 if o.scheme == "https" else 80)) == port


def changes_state(scope: Scope) -> bool:
    """The request can move the robot or change state: a method other than GET/HEAD/OPTIONS,
    or a WebSocket over which a client commands the robot."""
    if scope["type"] == "websocket":
        return scope.get("path", "") in WRITE_WEBSOCKETS
    return scope.get("method", "GET").upper() not in SAFE_METHODS


def _headers(scope: Scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in scope.get("headers", ()):
        key = k.decode("latin-1").lower()
        val = v.decode("latin-1")
        out[key] = f"{out[key]}; {val}" if key == "cookie" and key in out else out.get(key, val)
    return out


class AccessGuard:
    """ASGI middleware applying :class:`AccessRule` to every HTTP request and WebSocket handshake."""

    def __init__(self, app: ASGIApp, rule: AccessRule) -> None:
        self.app = app
        self.rule = rule

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        websocket = scope["type"] == "websocket"
        writes = changes_state(scope)
        path = scope.get("path", "")
        refusal = self.rule.host_refusal(headers)
        status = 400
        if refusal is None:
            refusal = self.rule.origin_refusal(headers, changes_state=writes, websocket=websocket)
            status = 403
        authorised = self.rule.authorised(headers)
        if refusal is None and not authorised and self.rule.needs_token(path, changes_state=writes):
            status = 401
            refusal = ("this request moves the robot or changes state: send Authorization: Bearer <token>"
                       if writes else "this server needs its token for reads too: send Authorization: "
                       "Bearer <token> (or enter it on the dashboard page)")
        if refusal is not None:
            if websocket:
                await _refuse_websocket(receive, send, refusal)
            else:
                await _refuse_http(send, status, refusal)
            return
        scope[AUTHORISED_KEY] = authorised
        await self.app(scope, receive, send)


async def _refuse_http(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail, "errors": []}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def _refuse_websocket(receive: Receive, send: Send, reason: str) -> None:
    message = await receive()  # websocket.connect
    if message.get("type") == "websocket.connect":
        # closing before accepting answers the handshake with HTTP 403; the reason fits a close frame
        await send({"type": "websocket.close", "code": 1008, "reason": reason[:120]})
