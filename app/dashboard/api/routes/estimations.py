from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, HTTPException, Query, status

from app.contracts.estimates import EstimationCreate, ForceHistoryPublic, ForcePoint, MethodsPublic
from app.contracts.runs import Run, RunCreated, RunsPublic

from ...motion import Refused
from ..deps import HubDep, RunsDep, StoreDep, TokenDep
from ._common import errors, refused_to_http

router = APIRouter(prefix="/api/estimations", tags=["estimations"])

EXAMPLES = {
    "joints": {"summary": "estimate the joints", "value": {"kind": "joints"}},
    "reference": {"summary": "the unloaded reference (tared forces are measured against it)",
                  "value": {"kind": "joints", "options": {"set_reference": True}}},
    "force": {"summary": "a tared force (after the reference, at its joints)", "value": {"kind": "force"}},
    "tracking": {"summary": "track the force for 10 s, untared (anywhere)",
                 "value": {"kind": "force", "options": {"track": True, "tare": False, "duration_s": 10}}},
}
"""The request bodies /docs offers (the first prefilled): each valid (a test posts them in order)."""


@router.post("", response_model=RunCreated, status_code=status.HTTP_201_CREATED,
             responses=errors(401, 409, 413, 422, 429, 503,
                              e409="a tared force needs an unloaded reference at the present joints",
                              e503="no estimators or no cameras"))
def create_estimation(body: Annotated[EstimationCreate, Body(openapi_examples=EXAMPLES)], runs: RunsDep,
                      _auth: TokenDep) -> RunCreated:
    """Queue an estimation of the joints or of the force on the sphere from the live images.
    Runs execute one at a time, in named phases (settle, capture, fit); follow one with
    GET /api/estimations/{id} or the state's ``active_run``. A force is tared by default:
    measured against the unloaded reference (a joints run with ``set_reference``), which
    cancels the model's static mismatch; an untared one is marked unreliable."""
    try:
        run = runs.submit(body)
    except Refused as exc:
        raise refused_to_http(exc) from None
    return RunCreated(id=run.id, status=run.status)


@router.get("", response_model=RunsPublic, responses=errors(422))
def list_estimations(
    store: StoreDep,
    limit: int = Query(50, ge=1, le=1000),
    status_filter: str | None = Query(None, alias="status", pattern="^(queued|running|done|failed|cancelled)$"),
) -> RunsPublic:
    """Runs, newest first (their results too: the page's history after a reload)."""
    data, total = store.list(limit=limit, status=status_filter)
    return RunsPublic(data=data, count=total)


@router.get("/methods", response_model=MethodsPublic)
def methods(runs: RunsDep) -> MethodsPublic:
    """Estimator methods per kind (the first is the default)."""
    return MethodsPublic(joints=list(runs.methods("joints")), force=list(runs.methods("force")),
                         unavailable=runs.estimators_unavailable)


@router.get("/force-history", response_model=ForceHistoryPublic)
def force_history(hub: HubDep) -> ForceHistoryPublic:
    """The recent reliable force estimates with their standard deviations, oldest first."""
    rows = hub.runs.force_history
    data = [ForcePoint(captured_at=r[0], force_n=list(r[1:4]), force_std_n=[x if x == x else 0.0 for x in r[4:7]])
            for r in rows]
    return ForceHistoryPublic(data=data, count=len(data))


@router.get("/{run_id}", response_model=Run, responses=errors(404, 422))
def get_estimation(run_id: str, store: StoreDep) -> Run:
    """One run: status, phase and progress, its estimate (with uncertainty), timings."""
    run = store.get(run_id)
    if run is None:
        raise HTTPException(status_code=404, detail=f"no estimation run {run_id!r}")
    return run


@router.delete("/{run_id}", response_model=Run,
               responses=errors(401, 404, 409, 422, e409="the run has already finished"))
def cancel_estimation(run_id: str, store: StoreDep, runs: RunsDep, _auth: TokenDep) -> Run:
    """Cancel a queued or running run (a running one stops at its next progress report)."""
    run = store.get(run_id)
    if run is None:
        raise HTTPException(status_code=404, detail=f"no estimation run {run_id!r}")
    if run.final:
        raise HTTPException(status_code=409, detail=f"run {run_id} is already {run.status}")
    after = runs.cancel(run_id)
    assert after is not None
    return after
