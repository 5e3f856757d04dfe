"""Researchers' routes: accounts, experiments, statistics, the agent's metrics, exports."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import Response, StreamingResponse
from sqlalchemy import select, update

from backend import db, schemas, stats
from backend.accounts import AccountError, create_account
from backend.models import Annotator, Experiment, Metric
from backend.routes.common import IdPath, engine, experiment_or_404, experiment_out
from backend.security import Principal, requires

router = APIRouter(prefix="/api/researcher", tags=["researcher"])
Researcher = Annotated[Principal, Depends(requires("researcher"))]


@router.get("/annotators", response_model=list[schemas.AnnotatorOut])
async def list_annotators(request: Request, who: Researcher):
    """All accounts."""
    with db.read(engine(request)) as conn:
        rows = conn.execute(select(Annotator).order_by(Annotator.id)).all()
        return [schemas.AnnotatorOut.model_validate(r, from_attributes=True) for r in rows]


@router.post(
    "/annotators",
    response_model=schemas.AnnotatorCreated,
    status_code=status.HTTP_201_CREATED,
    summary="Create an account; its token is in this answer only",
)
async def create_annotator(body: schemas.AnnotatorCreate, request: Request, who: Researcher):
    with db.write(engine(request)) as conn:
        try:
            token = create_account(conn, body.name, body.role)
        except AccountError as exc:
            raise HTTPException(
                status.HTTP_409_CONFLICT, f"The name {body.name!r} is taken."
            ) from exc
        row = conn.execute(select(Annotator).where(Annotator.name == body.name)).one()
    out = schemas.AnnotatorOut.model_validate(row, from_attributes=True)
    return schemas.AnnotatorCreated(**out.model_dump(), token=token)


@router.patch("/annotators/{annotator_id}", response_model=schemas.AnnotatorOut)
async def update_annotator(
    annotator_id: IdPath, body: schemas.AnnotatorUpdate, request: Request, who: Researcher
):
    """Deactivate or reactivate an account (its token stops working within seconds)."""
    if annotator_id == who.id and not body.active:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            "You cannot deactivate your own account (nobody could reactivate it from here); "
            "another researcher can, or an operator with `ubp2 token deactivate --name NAME`.",
        )
    with db.write(engine(request)) as conn:
        result = conn.execute(
            update(Annotator).where(Annotator.id == annotator_id).values(active=body.active)
        )
        if not result.rowcount:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"There is no account {annotator_id}.")
        row = conn.execute(select(Annotator).where(Annotator.id == annotator_id)).one()
    request.app.state.tokens.clear()
    return schemas.AnnotatorOut.model_validate(row, from_attributes=True)


@router.get("/experiments", response_model=list[schemas.ExperimentOut])
async def list_experiments(request: Request, who: Researcher):
    """All experiments with their status and budget use."""
    with db.read(engine(request)) as conn:
        rows = conn.execute(select(Experiment).order_by(Experiment.id)).all()
        return [experiment_out(r) for r in rows]


@router.patch("/experiments/{experiment_id}", response_model=schemas.ExperimentOut)
async def update_experiment(
    experiment_id: IdPath, body: schemas.ExperimentUpdate, request: Request, who: Researcher
):
    """Pause, resume or finish any experiment, or change its description."""
    with db.write(engine(request)) as conn:
        experiment_or_404(conn, experiment_id)
        changes = body.model_dump(exclude_none=True)
        if changes:
            conn.execute(update(Experiment).where(Experiment.id == experiment_id).values(**changes))
        return experiment_out(experiment_or_404(conn, experiment_id))


@router.get("/experiments/{experiment_id}/stats", response_model=schemas.StatsOut)
async def experiment_stats(experiment_id: IdPath, request: Request, who: Researcher):
    """Budget, label rate, queue depth, answer times, skip/equal rates, agreement, position bias."""
    with db.read(engine(request)) as conn:
        exp = experiment_or_404(conn, experiment_id)
        return schemas.StatsOut(experiment=experiment_out(exp), **stats.experiment_stats(conn, exp))


@router.get("/experiments/{experiment_id}/labels/timeline", response_model=schemas.TimelineOut)
async def label_timeline(
    experiment_id: IdPath,
    request: Request,
    who: Researcher,
    points: Annotated[int, Query(ge=2, le=5000)] = 400,
):
    """Standing labels over time, cumulative, for the dashboard's plot."""
    with db.read(engine(request)) as conn:
        experiment_or_404(conn, experiment_id)
        t, labels = stats.timeline(conn, experiment_id, points)
    return schemas.TimelineOut(t=t, labels=labels)


@router.get("/experiments/{experiment_id}/metrics", response_model=list[schemas.MetricRecord])
async def experiment_metrics(experiment_id: IdPath, request: Request, who: Researcher):
    """The agent's training metrics, in env-step order."""
    with db.read(engine(request)) as conn:
        experiment_or_404(conn, experiment_id)
        rows = conn.execute(
            select(Metric.env_step, Metric.data, Metric.created_at)
            .where(Metric.experiment_id == experiment_id)
            .order_by(Metric.env_step, Metric.id)
        ).all()
    return [schemas.MetricRecord(env_step=s, data=d, created_at=t) for s, d, t in rows]


@router.get(
    "/experiments/{experiment_id}/labels.jsonl",
    summary="Every label with its provenance, one JSON object per line",
    response_class=StreamingResponse,
)
async def export_jsonl(experiment_id: IdPath, request: Request, who: Researcher):
    with db.read(engine(request)) as conn:
        exp = experiment_or_404(conn, experiment_id)
        rows = list(stats.export_rows(conn, exp))
    return StreamingResponse(
        stats.to_jsonl(rows),
        media_type="application/x-ndjson",
        headers={"Content-Disposition": f'attachment; filename="{exp.name}-labels.jsonl"'},
    )


@router.get(
    "/experiments/{experiment_id}/labels.parquet",
    summary="Every label with its provenance, as a Parquet file",
    response_class=Response,
)
async def export_parquet(experiment_id: IdPath, request: Request, who: Researcher):
    with db.read(engine(request)) as conn:
        exp = experiment_or_404(conn, experiment_id)
        rows = list(stats.export_rows(conn, exp))
    return Response(
        stats.to_parquet(rows),
        media_type="application/vnd.apache.parquet",
        headers={"Content-Disposition": f'attachment; filename="{exp.name}-labels.parquet"'},
    )
