"""The web pages (annotator page and researcher dashboard) and their static files; no CDN.

The charting library comes from npm (`frontend/package.json`, installed by the setup command)
and is served from `frontend/node_modules` under `/vendor/`; only the files listed in
`VENDOR_FILES` are reachable there.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, RedirectResponse

from backend.app import FRONTEND_DIR

router = APIRouter(tags=["pages"], include_in_schema=False)

NODE_MODULES = FRONTEND_DIR / "node_modules"
# URL path under /vendor/ -> (file under node_modules, media type).
VENDOR_FILES = {
    "uplot/uPlot.iife.min.js": ("uplot/dist/uPlot.iife.min.js", "text/javascript"),
    "uplot/uPlot.min.css": ("uplot/dist/uPlot.min.css", "text/css"),
}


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


@router.get("/vendor/{name:path}")
async def vendor(name: str) -> FileResponse:
    """A file of an npm package the pages use (the allow-list above, nothing else)."""
    if name not in VENDOR_FILES:
        raise HTTPException(404, f"There is no vendored file {name!r}.")
    relative, media_type = VENDOR_FILES[name]
    path = NODE_MODULES / relative
    if not path.is_file():
        raise HTTPException(
            404,
            f"The JavaScript package file {relative} is not installed: "
            "run `npm ci` in frontend/ (scripts/setup.sh does).",
        )
    return FileResponse(path, media_type=media_type, headers={"Cache-Control": "max-age=3600"})
