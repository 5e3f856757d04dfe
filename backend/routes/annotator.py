"""Annotators' routes (people and the scripted teacher): next pair, label, undo, progress;
and the teacher's hidden oracle returns."""

from __future__ import annotations

import statistics
import time
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from backend import db, queue, schemas
from backend.models import Annotator, ClipOracle, Experiment, Label, Pair
from backend.routes.common import IdPath, conflict, engine, label_out, pair_view, settings
from backend.security import Principal, requires

router = APIRouter(prefix="/api/annotator", tags=["annotator"])
teacher_router = APIRouter(prefix="/api/teacher", tags=["teacher"])
Labeller = Annotated[Principal, Depends(requires("annotator", "teacher"))]
Teacher = Annotated[Principal, Depends(requires("teacher"))]

_MESSAGES = {
    "pair": "",
    "waiting": "The agent is preparing new queries…",
    "budget_reached": "This experiment has all the labels it asked for. Thank you!",
    "too_many_leases": "You hold the most pairs at once already; answer one of them first.",
}


@router.post(
    "/next",
    response_model=schemas.NextOut,
    summary="The next pair to answer, leased to you for a while",
)
async def next_pair(body: schemas.NextRequest, request: Request, who: Labeller):
    cfg = settings(request)
    with db.write(engine(request)) as conn:
        state, held = queue.next_pair(
            conn,
            who.id,
            exclude=body.exclude,
            experiment_id=body.experiment_id,
            lease_seconds=cfg.lease_seconds,
            max_leases=cfg.max_leases_per_annotator,
            teacher=who.role == "teacher",
            gold_only=body.gold_only and who.role == "teacher",
        )
        pair = pair_view(conn, request, held) if held is not None else None
    return schemas.NextOut(state=state, message=_MESSAGES[state], pair=pair)


@router.post(
    "/labels",
    response_model=schemas.LabelOut,
    summary="Answer a pair; sending the same submission id again returns the same label",
    responses={
        201: {"description": "accepted"},
        200: {"description": "this submission was accepted before (duplicate)"},
        409: {"description": "a different answer to the same pair, budget reached, pair retired"},
    },
)
async def post_label(
    body: schemas.LabelCreate, request: Request, response: Response, who: Labeller
) -> schemas.LabelOut:
    cfg = settings(request)
    undo_window = 0.0 if who.role == "teacher" else cfg.undo_window_seconds
    submission = queue.Submission(
        body.submission_id, body.pair_id, body.choice, body.left_clip_id, body.answer_ms
    )
    for attempt in range(2):
        try:
            with db.write(engine(request)) as conn:
                row, duplicate = queue.submit_label(
                    conn,
                    who.id,
                    submission,
                    undo_window=undo_window,
                    lease_seconds=cfg.lease_seconds,
                    teacher=who.role == "teacher",
                )
            break
        except (queue.ConflictError, queue.NotFoundError) as exc:
            raise conflict(exc) from None
        except IntegrityError:
            if attempt:  # a concurrent duplicate won twice: not a duplicate after all
                raise
    response.status_code = 200 if duplicate else 201
    return label_out(row, duplicate)


@router.post(
    "/labels/undo",
    response_model=schemas.UndoOut,
    summary="Take back your last label (within the undo window); the pair comes back to you",
)
async def undo(body: schemas.UndoRequest, request: Request, who: Labeller):
    cfg = settings(request)
    with db.write(engine(request)) as conn:
        try:
            row, lease_id = queue.undo_label(
                conn, who.id, body.label_id, lease_seconds=cfg.lease_seconds
            )
        except (queue.ConflictError, queue.NotFoundError) as exc:
            raise conflict(exc) from None
        pair = None
        if lease_id is not None:
            view = pair_view(conn, request, queue.lease_by_id(conn, lease_id))
            if queue.pair_view_row(conn, view.pair_id).status != "retired":
                pair = view
    return schemas.UndoOut(label=label_out(row), pair=pair)


@router.get("/me", response_model=schemas.ProgressOut, summary="Your account and progress")
async def me(request: Request, who: Labeller):
    now = time.time()
    with db.read(engine(request)) as conn:
        account = conn.execute(select(Annotator).where(Annotator.id == who.id)).one()
        rows = conn.execute(
            select(Label.created_at, Label.answer_ms, Label.undone_at, Label.experiment_id).where(
                Label.annotator_id == who.id
            )
        ).all()
        per_exp = conn.execute(
            select(Experiment.id, Experiment.name, func.count(Label.id))
            .join(Label, Label.experiment_id == Experiment.id)
            .where(Label.annotator_id == who.id, Label.undone_at.is_(None))
            .group_by(Experiment.id, Experiment.name)
            .order_by(Experiment.id)
        ).all()
    live = [r for r in rows if r.undone_at is None]
    times = [r.answer_ms for r in live if r.answer_ms is not None]
    return schemas.ProgressOut(
        annotator=schemas.AnnotatorOut.model_validate(account, from_attributes=True),
        labels=len(live),
        labels_last_hour=sum(r.created_at > now - 3600 for r in live),
        undone=len(rows) - len(live),
        median_answer_ms=statistics.median(times) if times else None,
        experiments=[
            schemas.ExperimentProgress(experiment_id=i, name=n, labels=c) for i, n, c in per_exp
        ],
    )


@teacher_router.get(
    "/pairs/{pair_id}/oracle",
    response_model=schemas.OracleOut,
    summary="The true returns of a pair's clips (teacher role only)",
)
async def oracle(pair_id: IdPath, request: Request, who: Teacher):
    with db.read(engine(request)) as conn:
        pair = conn.execute(
            select(Pair.id, Pair.clip_a_id, Pair.clip_b_id).where(Pair.id == pair_id)
        ).first()
        if pair is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"There is no pair {pair_id}.")
        rows = {
            r.clip_id: r
            for r in conn.execute(
                select(ClipOracle).where(ClipOracle.clip_id.in_([pair.clip_a_id, pair.clip_b_id]))
            ).all()
        }

    def view(clip_id: int) -> schemas.OracleClip:
        r = rows.get(clip_id)
        return schemas.OracleClip(
            clip_id=clip_id,
            true_return=r.true_return if r else None,
            success=r.success if r else None,
            rewards=r.rewards if r else None,
        )

    return schemas.OracleOut(pair_id=pair.id, a=view(pair.clip_a_id), b=view(pair.clip_b_id))
