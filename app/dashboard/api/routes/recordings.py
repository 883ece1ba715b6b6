"""``/api/recordings``: an experiment kept as one MCAP file (docs/recording.md)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse

from app.contracts.recordings import RecordingCreate, RecordingPublic, RecordingsPublic

from ...motion import Refused
from ...recorder import RecorderService
from ..deps import TokenDep
from ._common import errors, refused_to_http

router = APIRouter(prefix="/api/recordings", tags=["recordings"])


def _recorder(request: Request) -> RecorderService:
    return request.app.state.recorder


@router.post("", response_model=RecordingPublic, status_code=status.HTTP_201_CREATED,
             responses=errors(401, 409, 413, 422, e409="a recording is already running, or this is a replay"))
def create_recording(body: RecordingCreate, request: Request, _auth: TokenDep) -> RecordingPublic:
    """Start recording: every camera's frames (JPEG or PNG, capture times), the servos at the
    control rate, goals and setpoints, every estimate, the force stream, state changes, the 3-D
    scene for Foxglove, the robot configuration and calibration in use; until ``duration_s`` or
    ``max_bytes``, or DELETE. One at a time; it never slows the control loop or the estimator
    (what the writer cannot keep up with is dropped and counted in ``dropped``)."""
    try:
        return _recorder(request).start(body)
    except Refused as exc:
        raise refused_to_http(exc) from None


@router.get("", response_model=RecordingsPublic)
def list_recordings(request: Request) -> RecordingsPublic:
    """The recordings in the data directory, newest first (the running one with its live size)."""
    data = _recorder(request).list()
    return RecordingsPublic(data=data, count=len(data))


@router.get("/{rec_id}", response_model=RecordingPublic, responses=errors(404, 422))
def get_recording(rec_id: str, request: Request) -> RecordingPublic:
    """One recording: status, elapsed time, size, messages per topic, what was dropped."""
    rec = _recorder(request).get(rec_id)
    if rec is None:
        raise HTTPException(status_code=404, detail=f"no recording {rec_id!r}")
    return rec


@router.get("/{rec_id}/file", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}, "description": "the MCAP file"},
                       **errors(404, 409, 422, e409="the recording is still running")})
def download_recording(rec_id: str, request: Request) -> FileResponse:
    """The MCAP file of a finished recording (open it in Foxglove, or `trirod replay`)."""
    recorder = _recorder(request)
    rec = recorder.get(rec_id)
    path = recorder.path_of(rec_id)
    if rec is None or path is None or not path.is_file():
        raise HTTPException(status_code=404, detail=f"no recording {rec_id!r}")
    if rec.status == "recording":
        raise HTTPException(status_code=409, detail=f"recording {rec_id} is still running: stop it first")
    return FileResponse(path, media_type="application/octet-stream", filename=rec.file)


@router.delete("/{rec_id}", response_model=RecordingPublic, responses=errors(401, 404, 422))
def delete_recording(rec_id: str, request: Request, _auth: TokenDep) -> RecordingPublic:
    """A running recording: stop it (its file is finished and kept). A finished one: remove its
    file (the answer then says ``removed``)."""
    recorder = _recorder(request)
    rec = recorder.get(rec_id)
    if rec is None:
        raise HTTPException(status_code=404, detail=f"no recording {rec_id!r}")
    try:
        if rec.status == "recording":
            return recorder.stop(rec_id)
        return recorder.remove(rec_id)
    except KeyError:
        raise HTTPException(status_code=404, detail=f"no recording {rec_id!r}") from None
    except Refused as exc:
        raise refused_to_http(exc) from None
