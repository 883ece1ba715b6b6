"""Property-based test of the REST API against its own OpenAPI (schemathesis + hypothesis):
generated requests, valid and invalid, to every operation; no answer is a 5xx and every
answer conforms to the schema (status code, content type, body, headers).

The endless SSE stream is left out (a generated request never ends); it is tested by hand in
``test_api.py``, as is the WebSocket (not an OpenAPI operation)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from app.dashboard.main import create_app

from ..conftest_helpers import wait_for
from .._dashboard import DashboardClient, make_settings

# schemathesis's in-process transport names its host "testserver": this server serves that name
APP = create_app(make_settings(Path(tempfile.mkdtemp(prefix="trirod-fuzz-")), sim_force=(0.0, 0.0, 0.0),
                               allowed_hosts=("testserver",)))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP).exclude(path_regex="/stream$")


@pytest.fixture(scope="module", autouse=True)
def running_app():
    with DashboardClient(APP) as client:  # the lifespan: services started, stopped after the module
        # the first previews exist before any request (the one 503 a fresh server gives, by design)
        wait_for(lambda: client.get("/api/cameras/0/frame.jpg").status_code == 200, 60, what="a first preview")
        yield


@pytest.mark.timeout(120)
@schema.parametrize()
@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_every_operation_answers_within_its_contract(case):
    case.call_and_validate()
