"""Clip files, by signed URL (a `<video>` element cannot send an Authorization header).
Range requests are answered (206) so browsers can seek."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi.responses import FileResponse
from sqlalchemy import select

from backend import clips, db
from backend.models import Clip
from backend.routes.common import IdPath, engine, settings
from backend.security import check_clip_signature

router = APIRouter(tags=["clips"])


@router.get(
    "/clips/{clip_id}",
    summary="A clip's file (signed URL from a pair view); supports Range",
    response_class=FileResponse,
    responses={206: {"description": "partial content"}, 403: {"description": "bad or old link"}},
)
async def get_clip(
    clip_id: IdPath,
    request: Request,
    expires: Annotated[int, Query()],
    sig: Annotated[str, Query(max_length=64)],
):
    check_clip_signature(request.app.state.signing_key, clip_id, expires, sig)
    with db.read(engine(request)) as conn:
        row = conn.execute(select(Clip.path, Clip.content_type).where(Clip.id == clip_id)).first()
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"There is no clip {clip_id}.")
    try:
        path = clips.resolve(settings(request).clip_dir, row.path)
    except ValueError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"There is no clip {clip_id}.") from None
    if not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"Clip {clip_id}'s file is missing.")
    return FileResponse(
        path,
        media_type=row.content_type,
        headers={"Cache-Control": "private, max-age=3600, immutable"},
    )
