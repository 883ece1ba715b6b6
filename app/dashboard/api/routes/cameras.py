from __future__ import annotations

from fastapi import APIRouter, Header, HTTPException, Path, Query
from fastapi.responses import Response

from app.contracts.commands import CameraPublic, CamerasPublic

from ..deps import HubDep, PreviewsDep
from ._common import errors

router = APIRouter(prefix="/api/cameras", tags=["cameras"])


@router.get("", response_model=CamerasPublic)
def list_cameras(hub: HubDep, previews: PreviewsDep) -> CamerasPublic:
    """The calibrated cameras and where their live frames are."""
    snap = hub.snapshot()
    cams = [CameraPublic(index=i, name=c.name, width=c.width, height=c.height, frame_url=f"/api/cameras/{i}/frame.jpg")
            for i, c in enumerate(snap.setup.cameras)]
    frames = snap.frames
    return CamerasPublic(data=cams, count=len(cams), preview_size=None if frames is None else list(frames.size),
                         unavailable=snap.cameras_unavailable or previews.unavailable)


@router.get(
    "/{index}/frame.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "the latest live preview"},
               304: {"description": "the preview named by If-None-Match is still the latest"},
               **errors(404, 422, 503, e503="no camera source, or no frame yet")},
)
async def camera_frame(  # async: no blocking call, and the previews poll it ~30 times a second (no thread hop)
    hub: HubDep,
    previews: PreviewsDep,
    index: int = Path(..., ge=0, le=63),
    overlay: bool = Query(False, description="draw the model's projection (and the estimate) over the image"),
    if_none_match: str | None = Header(None, description='the ETag of the preview the client has ("seq"): 304 '
                                                          "while it is still the latest"),
) -> Response:
    """The latest live preview of camera ``index`` as JPEG, with or without the model drawn over it.
    ``X-Frame-Time`` is when its image was taken (Unix s); ``ETag`` its sequence number."""
    if previews.source is None:
        raise HTTPException(status_code=503, detail=previews.unavailable or "cameras not available")
    snap = hub.snapshot()
    count = len(snap.setup.cameras)
    if index >= count:
        raise HTTPException(status_code=404, detail=f"camera {index} does not exist (there are {count})")
    frames = snap.frames
    if frames is None or index >= len(frames.jpeg):
        raise HTTPException(status_code=503, detail=snap.cameras_unavailable or "no frame yet; retry shortly",
                            headers={"Retry-After": "1"})
    etag = f'"{frames.seq}"'
    headers = {"Cache-Control": "no-store", "ETag": etag, "X-Frame-Seq": str(frames.seq),
               "X-Frame-Time": f"{frames.time:.3f}"}
    if if_none_match == etag:
        return Response(status_code=304, headers=headers)
    data = (frames.jpeg_overlay if overlay else frames.jpeg)[index]
    return Response(data, media_type="image/jpeg", headers=headers)
