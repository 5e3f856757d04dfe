"""Routes anyone may call: health."""

from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import text

from backend import db
from backend.routes.common import engine

router = APIRouter(tags=["public"])


@router.get("/api/health", summary="Is the service up and its database reachable?")
async def health(request: Request) -> dict:
    with db.read(engine(request)) as conn:
        conn.execute(text("SELECT 1"))
    return {"status": "ok"}
