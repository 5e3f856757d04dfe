"""The web pages (annotator page and researcher dashboard) and their static files; no CDN."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, RedirectResponse

from backend.app import FRONTEND_DIR

router = APIRouter(tags=["pages"], include_in_schema=False)


def _page(name: str) -> FileResponse:
    path = FRONTEND_DIR / name
    if not path.is_file():
        raise HTTPException(404, f"The page {name} is not built into this installation.")
    return FileResponse(path, media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get("/")
async def index() -> RedirectResponse:
    return RedirectResponse("/annotate")


@router.get("/annotate")
async def annotate() -> FileResponse:
    return _page("annotate.html")


@router.get("/dashboard")
async def dashboard() -> FileResponse:
    return _page("dashboard.html")
