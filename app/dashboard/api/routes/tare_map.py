"""The tare map: untared vision estimates tared at every surveyed pose (``docs/teleop.md``)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, Request

from app.contracts.tare_map import TareMapCreate, TareMapPublic
from model.errors import InvalidRequest
from model.estimation.tare_map import fit_tare_map

from ... import tare_maps
from ..deps import SettingsDep, TokenDep
from ._common import errors

router = APIRouter(prefix="/api/tare-map", tags=["tare map"])


@router.get("", response_model=TareMapPublic, responses=errors(404, e404="no tare map: survey one"))
def get_tare_map(request: Request) -> TareMapPublic:
    """The map in use: where it was surveyed, what it learned of the model's mismatch."""
    kept = request.app.state.tare_map
    if kept is None:
        raise HTTPException(404, "no tare map: survey one (trirod tare-map survey) and PUT it here")
    return kept.public()


@router.put("", response_model=TareMapPublic, responses=errors(401, 413, 422))
def put_tare_map(body: TareMapCreate, request: Request, settings: SettingsDep, _auth: TokenDep) -> TareMapPublic:
    """Fit a map from a survey's points (the untared force of the unloaded robot at each pose)
    and use it from now on: an untared vision estimate at joints it covers is tared by it."""
    q = np.array([p.q_rad for p in body.points], dtype=float)
    f = np.array([p.force_n for p in body.points], dtype=float)
    if len({tuple(np.round(r, 6)) for r in q}) < 4:
        raise HTTPException(422, "points: at least 4 different poses are needed")
    try:
        tare_map = fit_tare_map(q, f)
    except InvalidRequest as exc:
        raise HTTPException(422, f"points: {exc}") from None
    kept = tare_maps.save(settings.data_dir, tare_map, body.source)
    request.app.state.tare_map = kept
    request.app.state.force.set_tare_map(tare_map)
    return kept.public()


@router.delete("", response_model=TareMapPublic, responses=errors(401, 404, e404="no tare map"))
def delete_tare_map(request: Request, settings: SettingsDep, _auth: TokenDep) -> TareMapPublic:
    """Stop using the map (untared vision carries the model's mismatch again) and remove its file."""
    kept = request.app.state.tare_map
    if kept is None:
        raise HTTPException(404, "no tare map")
    tare_maps.remove(settings.data_dir)
    request.app.state.tare_map = None
    request.app.state.force.set_tare_map(None)
    return kept.public()
