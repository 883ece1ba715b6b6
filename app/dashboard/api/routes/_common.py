"""Turning the services' answers into HTTP answers (routes only), and the error responses
every route documents."""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
from typing import Any

from fastapi import HTTPException

from app.contracts.commands import ErrorPublic

from ...motion import Refused

SERVICE_TIMEOUT_S = 3.0

_STATUS = {"invalid": 422, "conflict": 409, "unavailable": 503, "busy": 429}
RETRY_AFTER_S = 2
"""A 429 (the run queue full) says when to try again [s]: a single estimate takes about that."""


def refused_to_http(exc: Refused) -> HTTPException:
    """The HTTP answer of a refusal (with ``nearest_m`` in the error body when it names a point)."""
    code = _STATUS.get(exc.kind, 409)
    headers = {"Retry-After": str(RETRY_AFTER_S)} if code == 429 else None
    if exc.nearest_m is not None:
        return HTTPException(status_code=code, detail={"detail": exc.reason, "nearest_m": exc.nearest_m},
                             headers=headers)
    return HTTPException(status_code=code, detail=exc.reason, headers=headers)


async def await_service(fut: cf.Future) -> Any:
    """Wait for a service's answer without blocking a thread; 503 if it does not answer."""
    try:
        return await asyncio.wait_for(asyncio.wrap_future(fut), SERVICE_TIMEOUT_S)
    except Refused as exc:
        raise refused_to_http(exc) from None
    except asyncio.TimeoutError:
        raise HTTPException(status_code=503, detail="the robot's control loop did not answer in time; "
                                                    "try again") from None


def errors(*codes: int, **described: str) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route: each code with the one error body (:class:`ErrorPublic`)."""
    text = {401: "the token is missing or wrong", 404: "not found", 409: "refused in the present state",
            413: "request body too large", 422: "invalid input (the fields at fault in errors)",
            429: "too many runs waiting", 503: "a part of the setup is not available"}
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        out[code] = {"model": ErrorPublic, "description": described.get(f"e{code}", text.get(code, "error"))}
        if code == 429:
            out[code]["headers"] = {"Retry-After": {"description": "seconds to wait before trying again",
                                                    "schema": {"type": "integer", "minimum": 1}}}
    return out
