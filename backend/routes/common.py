"""Shared pieces of the routes: the engine, experiment lookup, building a pair's view."""

from __future__ import annotations

from typing import Annotated

from fastapi import HTTPException, Path, Request, status
from sqlalchemy import Connection, select

from backend import queue, schemas
from backend.models import Experiment
from backend.security import Principal, clip_url

IdPath = Annotated[int, Path(ge=1, le=schemas.DB_INT_MAX, description="an id")]
"""An id in a route's path: outside what the database stores it is a 422, not a 500."""


def engine(request: Request):
    return request.app.state.engine


def settings(request: Request):
    return request.app.state.settings


def experiment_or_404(conn: Connection, experiment_id: int, principal: Principal | None = None):
    """The experiment; an agent sees only its own."""
    row = conn.execute(select(Experiment).where(Experiment.id == experiment_id)).first()
    if row is None or (
        principal is not None and principal.role == "agent" and row.owner_id != principal.id
    ):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"There is no experiment {experiment_id}.")
    return row


def experiment_out(row: Experiment) -> schemas.ExperimentOut:
    return schemas.ExperimentOut.model_validate(row, from_attributes=True)


def pair_view(conn: Connection, request: Request, held: queue.Held) -> schemas.PairView:
    row = queue.pair_view_row(conn, held.pair_id)
    key = request.app.state.signing_key
    ttl = request.app.state.settings.clip_url_ttl_seconds

    def view(side: str) -> schemas.ClipView:
        clip_id = getattr(row, f"{side}_id")
        return schemas.ClipView(
            clip_id=clip_id,
            url=clip_url(key, clip_id, ttl),
            duration_s=getattr(row, f"{side}_duration"),
            frame_count=getattr(row, f"{side}_frames"),
            fps=getattr(row, f"{side}_fps"),
            width=getattr(row, f"{side}_width"),
            height=getattr(row, f"{side}_height"),
            env_step_start=getattr(row, f"{side}_start"),
            env_step_end=getattr(row, f"{side}_end"),
        )

    left, right = ("b", "a") if held.swapped else ("a", "b")
    return schemas.PairView(
        pair_id=row.id,
        lease_id=held.lease_id,
        lease_expires=held.expires,
        experiment=schemas.ExperimentBrief(
            id=row.experiment_id, name=row.name, task=row.task, description=row.description
        ),
        left=view(left),
        right=view(right),
    )


def label_out(row, duplicate: bool = False) -> schemas.LabelOut:
    return schemas.LabelOut(
        id=row.id,
        pair_id=row.pair_id,
        submission_id=row.submission_id,
        choice=row.choice,
        preference=row.preference,
        left_clip_id=row.left_clip_id,
        right_clip_id=row.right_clip_id,
        answer_ms=row.answer_ms,
        created_at=row.created_at,
        final_at=row.final_at,
        undone_at=row.undone_at,
        duplicate=duplicate,
    )


def conflict(exc: Exception) -> HTTPException:
    if isinstance(exc, queue.NotFoundError):
        return HTTPException(status.HTTP_404_NOT_FOUND, str(exc))
    return HTTPException(status.HTTP_409_CONFLICT, str(exc))
