"""The agent worker's routes: experiments, clip uploads, pairs, the label feed, metrics."""

from __future__ import annotations

import asyncio
import hashlib
import time
from typing import Annotated, Literal

from fastapi import (
    APIRouter,
    Depends,
    File,
    Form,
    HTTPException,
    Query,
    Request,
    UploadFile,
    status,
)
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from sqlalchemy import insert, select, update

from backend import clips, db, queue, schemas
from backend.errors import describe
from backend.models import Clip, ClipOracle, Experiment, Lease, Metric, Pair
from backend.routes.common import IdPath, engine, experiment_or_404, experiment_out, settings
from backend.security import Principal, requires

router = APIRouter(prefix="/api/agent", tags=["agent"])
Agent = Annotated[Principal, Depends(requires("agent"))]


@router.post(
    "/experiments",
    response_model=schemas.ExperimentOut,
    summary="Create an experiment, or get it back when one with this name and settings exists",
    responses={409: {"description": "the name is taken with other settings or by another agent"}},
)
async def create_experiment(body: schemas.ExperimentCreate, request: Request, agent: Agent):
    with db.write(engine(request)) as conn:
        row = conn.execute(select(Experiment).where(Experiment.name == body.name)).first()
        if row is not None:
            same = (row.owner_id, row.task, row.method, row.budget, row.redundancy) == (
                agent.id,
                body.task,
                body.method,
                body.budget,
                body.redundancy,
            )
            if not same:
                raise HTTPException(
                    status.HTTP_409_CONFLICT,
                    f"An experiment named {body.name!r} exists with other settings "
                    "(or belongs to another agent); choose another name.",
                )
            return JSONResponse(experiment_out(row).model_dump(mode="json"), status_code=200)
        conn.execute(
            insert(Experiment).values(
                owner_id=agent.id,
                created_at=time.time(),
                status="running",
                labels_count=0,
                **body.model_dump(),
            )
        )
        row = conn.execute(select(Experiment).where(Experiment.name == body.name)).one()
        return JSONResponse(experiment_out(row).model_dump(mode="json"), status_code=201)


@router.get("/experiments/{experiment_id}", response_model=schemas.ExperimentOut)
async def get_experiment(experiment_id: IdPath, request: Request, agent: Agent):
    """One of your experiments."""
    with db.read(engine(request)) as conn:
        return experiment_out(experiment_or_404(conn, experiment_id, agent))


@router.patch("/experiments/{experiment_id}", response_model=schemas.ExperimentOut)
async def update_experiment(
    experiment_id: IdPath, body: schemas.ExperimentUpdate, request: Request, agent: Agent
):
    """Pause, resume or finish an experiment, or change its description."""
    with db.write(engine(request)) as conn:
        experiment_or_404(conn, experiment_id, agent)
        changes = body.model_dump(exclude_none=True)
        if changes:
            conn.execute(update(Experiment).where(Experiment.id == experiment_id).values(**changes))
        return experiment_out(experiment_or_404(conn, experiment_id, agent))


@router.post(
    "/experiments/{experiment_id}/clips",
    response_model=schemas.ClipOut,
    summary="Upload a clip (multipart: `meta` JSON + `file`); the same file twice is one clip",
    responses={
        201: {"description": "stored"},
        400: {"description": "checksum mismatch or empty file"},
        413: {"description": "larger than the limit"},
        415: {"description": "not an MP4/WebM file"},
    },
)
async def upload_clip(
    experiment_id: IdPath,
    request: Request,
    agent: Agent,
    meta: Annotated[str, Form(description="ClipMeta as JSON")],
    file: Annotated[UploadFile, File(description="the MP4 (h264) or WebM (vp9) file")],
):
    try:
        info = schemas.ClipMeta.model_validate_json(meta)
    except ValidationError as exc:
        raise HTTPException(422, "meta: " + describe(exc.errors())) from None
    if info.env_step_end < info.env_step_start:
        raise HTTPException(422, "meta: env_step_end is before env_step_start")
    cfg = settings(request)
    eng = engine(request)
    with db.read(eng) as conn:
        experiment_or_404(conn, experiment_id, agent)
        existing = _clip_by_sha(conn, experiment_id, info.sha256)
    if existing is not None and (cfg.clip_dir / existing.path).is_file():
        return JSONResponse(_clip_out(existing).model_dump(mode="json"), status_code=200)
    try:
        rel, size = clips.store(
            file.file,
            cfg.clip_dir,
            sha256=info.sha256,
            codec=info.codec,
            max_bytes=cfg.max_clip_bytes,
        )
    except clips.ClipRejectedError as exc:
        raise HTTPException(exc.status, str(exc)) from None
    with db.write(eng) as conn:
        row = _clip_by_sha(conn, experiment_id, info.sha256)
        if row is None:
            fields = info.model_dump(exclude={"true_return", "success", "rewards"})
            clip_id = conn.execute(
                insert(Clip).values(
                    experiment_id=experiment_id,
                    path=rel,
                    content_type=clips.CONTENT_TYPES[info.codec][0],
                    size_bytes=size,
                    created_at=time.time(),
                    **fields,
                )
            ).inserted_primary_key[0]
            if info.true_return is not None:
                conn.execute(
                    insert(ClipOracle).values(
                        clip_id=clip_id,
                        true_return=info.true_return,
                        success=info.success,
                        rewards=info.rewards,
                    )
                )
            row = _clip_by_sha(conn, experiment_id, info.sha256)
        return JSONResponse(_clip_out(row).model_dump(mode="json"), status_code=201)


def _clip_by_sha(conn, experiment_id: int, sha256: str):
    return conn.execute(
        select(Clip).where(Clip.experiment_id == experiment_id, Clip.sha256 == sha256)
    ).first()


def _clip_out(row: Clip) -> schemas.ClipOut:
    return schemas.ClipOut.model_validate(row, from_attributes=True)


def _drawn_gold(experiment_id: int, key: str, fraction: float) -> bool:
    """Whether the service makes this pair gold: a fixed draw per (experiment, key), so the
    same pair created twice is gold or not both times."""
    if fraction <= 0:
        return False
    digest = hashlib.sha256(f"{experiment_id}:{key}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64 < fraction


def _pair_out(row) -> schemas.PairOut:
    return schemas.PairOut(
        id=row.id,
        key=row.key,
        clip_a=row.clip_a_id,
        clip_b=row.clip_b_id,
        score=row.score,
        uncertainty=row.uncertainty,
        round=row.round,
        gold=row.gold,
        status=row.status,
        labels_needed=row.labels_needed,
        labels_count=row.labels_count,
        created_at=row.created_at,
    )


@router.post(
    "/experiments/{experiment_id}/pairs",
    response_model=schemas.PairBatchOut,
    summary="Create pairs of stored clips; a key seen before returns the existing pair",
)
async def create_pairs(
    experiment_id: IdPath, body: schemas.PairBatch, request: Request, agent: Agent
):
    now = time.time()
    with db.write(engine(request)) as conn:
        exp = experiment_or_404(conn, experiment_id, agent)
        keys = [p.key for p in body.pairs]
        if len(set(keys)) != len(keys):
            raise HTTPException(422, "pairs: a key appears more than once in this batch")
        wanted = {c for p in body.pairs for c in (p.clip_a, p.clip_b)}
        known = set(
            conn.execute(
                select(Clip.id).where(Clip.experiment_id == experiment_id, Clip.id.in_(wanted))
            ).scalars()
        )
        if missing := sorted(wanted - known):
            raise HTTPException(
                422, f"pairs: clips {missing} are not stored in experiment {experiment_id}"
            )
        for p in body.pairs:
            if p.clip_a == p.clip_b:
                raise HTTPException(
                    422, f"pairs: pair {p.key!r} compares clip {p.clip_a} with itself"
                )
        existing = {
            r.key: r
            for r in conn.execute(
                select(Pair).where(Pair.experiment_id == experiment_id, Pair.key.in_(keys))
            ).all()
        }
        for p in body.pairs:
            old = existing.get(p.key)
            if old is not None and (old.clip_a_id, old.clip_b_id) != (p.clip_a, p.clip_b):
                raise HTTPException(
                    status.HTTP_409_CONFLICT,
                    f"Pair key {p.key!r} already names pair {old.id} with other clips.",
                )
        new = [p for p in body.pairs if p.key not in existing]
        if new:
            gold = {
                p.key: p.gold or _drawn_gold(experiment_id, p.key, exp.gold_fraction) for p in new
            }
            needed = {k: exp.redundancy + int(g) for k, g in gold.items()}
            conn.execute(
                insert(Pair),
                [
                    dict(
                        experiment_id=experiment_id,
                        key=p.key,
                        clip_a_id=p.clip_a,
                        clip_b_id=p.clip_b,
                        score=p.score,
                        uncertainty=p.uncertainty,
                        round=p.round,
                        gold=gold[p.key],
                        status="pending",
                        labels_needed=needed[p.key],
                        labels_count=0,
                        created_at=now,
                    )
                    for p in new
                ],
            )
            ids = dict(
                conn.execute(
                    select(Pair.key, Pair.id).where(
                        Pair.experiment_id == experiment_id, Pair.key.in_([p.key for p in new])
                    )
                ).all()
            )
            conn.execute(
                insert(Lease),
                [
                    dict(pair_id=ids[p.key], slot=s, lease_expires=0.0, swapped=False)
                    for p in new
                    for s in range(needed[p.key])
                ],
            )
        rows = {
            r.key: r
            for r in conn.execute(
                select(Pair).where(Pair.experiment_id == experiment_id, Pair.key.in_(keys))
            ).all()
        }
        return schemas.PairBatchOut(pairs=[_pair_out(rows[k]) for k in keys], created=len(new))


@router.get("/experiments/{experiment_id}/pairs", response_model=list[schemas.PairOut])
async def list_pairs(
    experiment_id: IdPath,
    request: Request,
    agent: Agent,
    status_: Annotated[
        Literal["pending", "leased", "labelled", "retired"] | None,
        Query(alias="status"),
    ] = None,
):
    """Your experiment's pairs (optionally of one status), e.g. to resume after a restart."""
    with db.read(engine(request)) as conn:
        experiment_or_404(conn, experiment_id, agent)
        query = select(Pair).where(Pair.experiment_id == experiment_id).order_by(Pair.id)
        if status_ is not None:
            query = query.where(Pair.status == status_)
        return [_pair_out(r) for r in conn.execute(query).all()]


@router.post(
    "/experiments/{experiment_id}/pairs/retire",
    response_model=schemas.RetireOut,
    summary="Withdraw pairs no longer worth asking about (labelled pairs stay labelled)",
)
async def retire_pairs(
    experiment_id: IdPath, body: schemas.RetireRequest, request: Request, agent: Agent
):
    now = time.time()
    with db.write(engine(request)) as conn:
        experiment_or_404(conn, experiment_id, agent)
        retired = []
        for key in dict.fromkeys(body.keys):
            result = conn.execute(
                update(Pair)
                .where(
                    Pair.experiment_id == experiment_id,
                    Pair.key == key,
                    Pair.status.in_(queue.OPEN_PAIR),
                )
                .values(status="retired", retired_at=now)
            )
            if result.rowcount:
                retired.append(key)
        not_retired = [k for k in dict.fromkeys(body.keys) if k not in retired]
        return schemas.RetireOut(retired=retired, not_retired=not_retired)


@router.get(
    "/experiments/{experiment_id}/labels",
    response_model=schemas.FeedOut,
    summary="Labels after a cursor, final ones only (past their undo window); long-polls",
)
async def label_feed(
    experiment_id: IdPath,
    request: Request,
    agent: Agent,
    after: Annotated[
        int, Query(ge=0, le=schemas.DB_INT_MAX, description="the cursor of the previous answer")
    ] = 0,
    wait: Annotated[float, Query(ge=0, le=300, description="seconds to wait for labels")] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 1000,
):
    eng = engine(request)
    deadline = time.monotonic() + min(wait, settings(request).long_poll_max_seconds)
    with db.read(eng) as conn:
        experiment_or_404(conn, experiment_id, agent)
    while True:
        with db.read(eng) as conn:
            rows, cursor, waiting, next_final = queue.feed(conn, experiment_id, after, limit)
        left = deadline - time.monotonic()
        if rows or left <= 0:
            break
        pause = 0.25 if next_final is None else max(0.01, min(0.25, next_final - time.time()))
        await asyncio.sleep(min(pause, left))
    return schemas.FeedOut(
        labels=[
            schemas.FeedLabel(
                id=r.id,
                pair_id=r.pair_id,
                pair_key=r.pair_key,
                preference=r.preference,
                annotator_id=r.annotator_id,
                annotator_role=r.annotator_role,
                created_at=r.created_at,
            )
            for r in rows
        ],
        cursor=cursor,
        waiting_final=waiting,
    )


@router.post("/experiments/{experiment_id}/metrics", response_model=schemas.MetricsOut)
async def post_metrics(
    experiment_id: IdPath, body: schemas.MetricsBatch, request: Request, agent: Agent
):
    """Training metrics for the dashboard: records with `env_step` and any numbers."""
    now = time.time()
    for i, record in enumerate(body.records):
        step = record.get("env_step")
        if (
            not isinstance(step, int)
            or isinstance(step, bool)
            or not 0 <= step <= schemas.DB_INT_MAX
        ):
            raise HTTPException(
                422, f"records.{i}: needs env_step, a whole number from 0 to {schemas.DB_INT_MAX}"
            )
    with db.write(engine(request)) as conn:
        experiment_or_404(conn, experiment_id, agent)
        conn.execute(
            insert(Metric),
            [
                dict(experiment_id=experiment_id, env_step=r["env_step"], data=r, created_at=now)
                for r in body.records
            ],
        )
    return schemas.MetricsOut(stored=len(body.records))
