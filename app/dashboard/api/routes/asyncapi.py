"""``GET /asyncapi.json``: the WebSockets described where a client finds them, beside
``/openapi.json`` (OpenAPI has no words for a WebSocket): an AsyncAPI 3.0 document whose
message payloads are the contracts themselves (:class:`app.contracts.state.StatePublic`,
:data:`model.fusion.FORCE_MESSAGE_SCHEMA`, the teleoperation messages of
:mod:`app.contracts.teleop`), generated, never written by hand.
"""

from __future__ import annotations

import copy
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from pydantic import TypeAdapter

from app.contracts.state import StatePublic
from app.contracts.teleop import ClientMessage, ServerMessage
from app.version import package_version
from model.fusion import FORCE_MESSAGE_SCHEMA

router = APIRouter(include_in_schema=False)

WEBSOCKETS = ("/api/state/ws", "/api/force/ws", "/api/teleop", "/viser/")
"""The WebSocket addresses the document describes (a test checks it against the app's routes)."""


def _with_components(schema: dict[str, Any], components: dict[str, Any]) -> dict[str, Any]:
    """A pydantic schema's ``$defs`` moved into ``components.schemas`` (refs rewritten)."""
    schema = copy.deepcopy(schema)
    defs = schema.pop("$defs", {})

    def fix(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: (v.replace("#/$defs/", "#/components/schemas/") if k == "$ref" and isinstance(v, str)
                        else fix(v)) for k, v in node.items()}
        if isinstance(node, list):
            return [fix(v) for v in node]
        return node

    for name, d in defs.items():
        components[name] = fix(d)
    return fix(schema)


def _query(name: str, description: str, schema: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    return name, {**schema, "description": description}


def asyncapi_document(host: str, *, auth_required: bool) -> dict[str, Any]:
    """The AsyncAPI 3.0 document of the dashboard's WebSockets, served at ``host``."""
    schemas: dict[str, Any] = {}
    schemas["StatePublic"] = _with_components(StatePublic.model_json_schema(), schemas)
    force = copy.deepcopy(FORCE_MESSAGE_SCHEMA)
    force.pop("$schema", None)
    force.pop("$id", None)
    schemas["ForceMessage"] = force
    schemas["TeleopClientMessage"] = _with_components(TypeAdapter(ClientMessage).json_schema(), schemas)
    schemas["TeleopServerMessage"] = _with_components(TypeAdapter(ServerMessage).json_schema(), schemas)
    rate = {"type": "number", "minimum": 1, "maximum": 100}
    state_query = dict([_query("rate_hz", "messages per second (default 30)", rate),
                        _query("on_change", "only new states, and one a second as a heartbeat (default false)",
                               {"type": "boolean"})])
    force_query = dict([_query("rate_hz", "every servo reading at the control rate (100, the default), else "
                                          "every n-th reading", rate)])
    token = ("With a token (the server off loopback) the handshake needs it: `Authorization: Bearer TOKEN` or the "
             "page's `trirod_token` cookie (reads without it only with --allow-anonymous-read). ")
    doc: dict[str, Any] = {
        "asyncapi": "3.0.0",
        "info": {
            "title": "TriRod dashboard WebSockets",
            "version": package_version(),
            "description": ("The streams of `trirod serve` (the REST API is in /openapi.json, the same version). "
                            "Each message is one JSON text frame. " + token +
                            "The state is also sent as server-sent events: GET /api/state/stream."),
        },
        "defaultContentType": "application/json",
        "servers": {"dashboard": {"host": host, "protocol": "ws",
                                  "description": "the server that served this document (wss behind TLS)"}},
        "channels": {
            "state": {
                "address": "/api/state/ws",
                "title": "the state",
                "description": "The dashboard's state (as GET /api/state) at rate_hz. Read-only.",
                "messages": {"state": {"name": "state", "title": "StatePublic",
                                       "payload": {"$ref": "#/components/schemas/StatePublic"}}},
                "bindings": {"ws": {"method": "GET", "query": {"type": "object", "properties": state_query}}},
            },
            "force": {
                "address": "/api/force/ws",
                "title": "the force stream",
                "description": ("One message per servo reading: the fused force on the sphere with its covariance, "
                                "its sources (vision, currents), whether it measures the force (`information`) "
                                "and whether the servo model is calibrated (docs/fusion.md). For a haptic master; "
                                "read-only."),
                "messages": {"force": {"name": "force", "title": "ForceMessage",
                                       "payload": {"$ref": "#/components/schemas/ForceMessage"}}},
                "bindings": {"ws": {"method": "GET", "query": {"type": "object", "properties": force_query}}},
            },
            "teleop": {
                "address": "/api/teleop",
                "title": "teleoperation",
                "description": ("A haptic master takes control (one holder at a time, explicitly), streams its handle "
                                "(position, deadman, clutch) and gets the force to render every control period; "
                                "the others watch (docs/teleop.md). It commands the robot: the page's own origin "
                                "only, and the token even to watch when the server has one."),
                "messages": {
                    "fromClient": {"name": "fromClient", "title": "hello, mapping, take, release, sample",
                                   "payload": {"$ref": "#/components/schemas/TeleopClientMessage"}},
                    "fromServer": {"name": "fromServer", "title": "status, force, stats, error",
                                   "payload": {"$ref": "#/components/schemas/TeleopServerMessage"}}},
            },
            "view": {
                "address": "/viser/",
                "title": "the 3-D view",
                "description": ("viser's own protocol (binary msgpack frames, subprotocol `viser-v<version>`), proxied "
                                "for the page's 3-D view. Its controls are view options only: nothing sent here "
                                "moves the robot. Not a client API."),
                "messages": {"viser": {"name": "viser", "contentType": "application/octet-stream",
                                       "payload": {"type": "string", "format": "binary"}}},
            },
        },
        "operations": {
            "sendState": {"action": "send", "channel": {"$ref": "#/channels/state"},
                          "summary": "the server sends the state",
                          "messages": [{"$ref": "#/channels/state/messages/state"}]},
            "sendForce": {"action": "send", "channel": {"$ref": "#/channels/force"},
                          "summary": "the server sends a force message per servo reading",
                          "messages": [{"$ref": "#/channels/force/messages/force"}]},
            "receiveTeleop": {"action": "receive", "channel": {"$ref": "#/channels/teleop"},
                              "summary": "a master's messages: who it is, its mapping, take, release, samples",
                              "messages": [{"$ref": "#/channels/teleop/messages/fromClient"}]},
            "sendTeleop": {"action": "send", "channel": {"$ref": "#/channels/teleop"},
                           "summary": "status on each change of control, a force message every control period, stats",
                           "messages": [{"$ref": "#/channels/teleop/messages/fromServer"}]},
            "exchangeView": {"action": "send", "channel": {"$ref": "#/channels/view"},
                             "summary": "the 3-D view's scene updates",
                             "messages": [{"$ref": "#/channels/view/messages/viser"}]},
        },
        "components": {"schemas": schemas},
    }
    if auth_required:
        doc["components"]["securitySchemes"] = {"bearer": {"type": "httpBearerToken", "scheme": "bearer"}}
        doc["servers"]["dashboard"]["security"] = [{"$ref": "#/components/securitySchemes/bearer"}]
    return doc


@router.get("/asyncapi.json")
async def asyncapi(request: Request) -> JSONResponse:
    """The AsyncAPI document of the WebSockets (public, as /openapi.json)."""
    host = request.headers.get("host") or "127.0.0.1:8080"
    return JSONResponse(asyncapi_document(host, auth_required=request.app.state.settings.auth_required))
