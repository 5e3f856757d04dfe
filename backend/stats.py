"""Per-experiment statistics for researchers, and the label export."""

from __future__ import annotations

import json
import math
import statistics
import time
from collections import defaultdict
from collections.abc import Iterator
from itertools import combinations, pairwise

from sqlalchemy import Connection, func, select

from backend.models import Annotator, Clip, Experiment, Label, Lease, Pair

ANSWER_MS_BINS = (1000, 2000, 3000, 5000, 8000, 13000, 21000, 34000)


def _binomial_two_sided(k: int, n: int) -> float:
    """P-value of k successes in n fair coin flips (two-sided, exact up to n=2000, normal
    approximation above)."""
    if n == 0:
        return 1.0
    if n > 2000:
        z = abs(k - n / 2) / math.sqrt(n / 4)
        return math.erfc(z / math.sqrt(2))
    pmf = [math.comb(n, i) / 2**n for i in range(n + 1)]
    observed = pmf[k]
    return min(1.0, sum(p for p in pmf if p <= observed * (1 + 1e-9)))


def _histogram(values: list[int]) -> dict[str, int]:
    edges = (0, *ANSWER_MS_BINS)
    counts = {f"{lo}-{hi}": 0 for lo, hi in pairwise(edges)}
    counts[f"{ANSWER_MS_BINS[-1]}+"] = 0
    for v in values:
        for lo, hi in pairwise(edges):
            if lo <= v < hi:
                counts[f"{lo}-{hi}"] += 1
                break
        else:
            counts[f"{ANSWER_MS_BINS[-1]}+"] += 1
    return counts


def _agreement(labels_by_pair: dict[int, list[str]]) -> tuple[float | None, int]:
    """Share of agreeing pairs of decisive answers, over pairs with ≥ 2 of them."""
    agree = total = pairs = 0
    for prefs in labels_by_pair.values():
        decisive = [p for p in prefs if p in ("a", "b")]
        if len(decisive) < 2:
            continue
        pairs += 1
        for x, y in combinations(decisive, 2):
            total += 1
            agree += x == y
    return (agree / total if total else None), pairs


def experiment_stats(conn: Connection, experiment: Experiment) -> dict:
    now = time.time()
    rows = conn.execute(
        select(
            Label.pair_id,
            Label.choice,
            Label.preference,
            Label.answer_ms,
            Label.created_at,
            Label.undone_at,
            Annotator.role,
            Annotator.id.label("annotator_id"),
            Pair.created_at.label("pair_created_at"),
        )
        .join(Annotator, Annotator.id == Label.annotator_id)
        .join(Pair, Pair.id == Label.pair_id)
        .where(Label.experiment_id == experiment.id)
    ).all()
    live = [r for r in rows if r.undone_at is None]
    n = len(live)
    decisive = [r for r in live if r.choice in ("left", "right")]
    lefts = sum(r.choice == "left" for r in decisive)
    answer_ms = [r.answer_ms for r in live if r.answer_ms is not None]
    times = sorted(r.created_at for r in live)
    span_h = (times[-1] - times[0]) / 3600 if len(times) > 1 else 0.0

    human: dict[int, list[str]] = defaultdict(list)
    teacher: dict[int, list[str]] = defaultdict(list)
    for r in live:
        (teacher if r.role == "teacher" else human)[r.pair_id].append(r.preference)
    human_agreement, human_pairs = _agreement(human)
    agree = total = gold_pairs = 0
    for pair_id, truth in teacher.items():
        answers = [p for p in human.get(pair_id, []) if p in ("a", "b")]
        if not answers or truth[0] not in ("a", "b"):
            continue
        gold_pairs += 1
        total += len(answers)
        agree += sum(p == truth[0] for p in answers)

    by_status = dict(
        conn.execute(
            select(Pair.status, func.count())
            .where(Pair.experiment_id == experiment.id)
            .group_by(Pair.status)
        ).all()
    )
    queue = conn.execute(
        select(func.count(func.distinct(Pair.id)))
        .select_from(Lease)
        .join(Pair, Pair.id == Lease.pair_id)
        .where(
            Pair.experiment_id == experiment.id,
            Pair.status.in_(("pending", "leased")),
            Lease.label_id.is_(None),
            (Lease.annotator_id.is_(None)) | (Lease.lease_expires <= now),
        )
    ).scalar_one()
    waits = [r.created_at - r.pair_created_at for r in live]
    return dict(
        budget_spent=experiment.labels_count,
        budget_remaining=max(0, experiment.budget - experiment.labels_count),
        labels_total=n,
        labels_undone=len(rows) - n,
        labels_last_hour=sum(t > now - 3600 for t in times),
        labels_per_hour=(n / span_h) if span_h * 60 >= 1 else None,
        queue_depth=queue if experiment.status == "running" else 0,
        pairs_total=sum(by_status.values()),
        pairs_by_status={
            s: by_status.get(s, 0) for s in ("pending", "leased", "labelled", "retired")
        },
        median_answer_ms=statistics.median(answer_ms) if answer_ms else None,
        answer_ms_histogram=_histogram(answer_ms),
        skip_rate=(sum(r.choice == "skip" for r in live) / n) if n else None,
        equal_rate=(sum(r.choice == "equal" for r in live) / n) if n else None,
        left_rate=(lefts / len(decisive)) if decisive else None,
        position_bias_p=_binomial_two_sided(lefts, len(decisive)) if decisive else None,
        annotator_agreement=human_agreement,
        annotator_agreement_pairs=human_pairs,
        teacher_agreement=(agree / total) if total else None,
        teacher_agreement_pairs=gold_pairs,
        median_pair_to_label_s=statistics.median(waits) if waits else None,
        annotators=len({r.annotator_id for r in live}),
    )


def timeline(conn: Connection, experiment_id: int, points: int) -> tuple[list, list]:
    """Cumulative standing labels over time: every k-th label (and the last), ≤ `points`."""
    times = list(
        conn.execute(
            select(Label.created_at)
            .where(Label.experiment_id == experiment_id, Label.undone_at.is_(None))
            .order_by(Label.created_at)
        ).scalars()
    )
    if not times:
        return [], []
    k = max(1, math.ceil(len(times) / points))
    idx = list(range(0, len(times), k))
    if idx[-1] != len(times) - 1:
        idx.append(len(times) - 1)
    return [times[i] for i in idx], [i + 1 for i in idx]


EXPORT_FIELDS = (
    "label_id",
    "experiment",
    "pair_id",
    "pair_key",
    "pair_score",
    "pair_uncertainty",
    "pair_round",
    "gold",
    "annotator",
    "annotator_role",
    "choice",
    "preference",
    "left_clip_id",
    "right_clip_id",
    "clip_a_id",
    "clip_b_id",
    "clip_a_sha256",
    "clip_b_sha256",
    "clip_a_env_steps",
    "clip_b_env_steps",
    "task",
    "seed_a",
    "seed_b",
    "camera",
    "checkpoint_a",
    "checkpoint_b",
    "answer_ms",
    "pair_created_at",
    "created_at",
    "final_at",
    "undone_at",
)


def export_rows(conn: Connection, experiment: Experiment) -> Iterator[dict]:
    """Every label of the experiment (undone ones included, marked) with its provenance."""
    a = Clip.__table__.alias("a")
    b = Clip.__table__.alias("b")
    query = (
        select(
            Label.id,
            Label.pair_id,
            Pair.key,
            Pair.score,
            Pair.uncertainty,
            Pair.round,
            Pair.gold,
            Annotator.name,
            Annotator.role,
            Label.choice,
            Label.preference,
            Label.left_clip_id,
            Label.right_clip_id,
            Pair.clip_a_id,
            Pair.clip_b_id,
            a.c.sha256.label("a_sha"),
            b.c.sha256.label("b_sha"),
            a.c.env_step_start.label("a_start"),
            a.c.env_step_end.label("a_end"),
            b.c.env_step_start.label("b_start"),
            b.c.env_step_end.label("b_end"),
            a.c.task,
            a.c.seed.label("a_seed"),
            b.c.seed.label("b_seed"),
            a.c.camera,
            a.c.checkpoint.label("a_ckpt"),
            b.c.checkpoint.label("b_ckpt"),
            Label.answer_ms,
            Pair.created_at.label("pair_created_at"),
            Label.created_at,
            Label.final_at,
            Label.undone_at,
        )
        .join(Pair, Pair.id == Label.pair_id)
        .join(Annotator, Annotator.id == Label.annotator_id)
        .join(a, a.c.id == Pair.clip_a_id)
        .join(b, b.c.id == Pair.clip_b_id)
        .where(Label.experiment_id == experiment.id)
        .order_by(Label.id)
    )
    for r in conn.execute(query):
        yield dict(
            zip(
                EXPORT_FIELDS,
                (
                    r.id,
                    experiment.name,
                    r.pair_id,
                    r.key,
                    r.score,
                    r.uncertainty,
                    r.round,
                    bool(r.gold),
                    r.name,
                    r.role,
                    r.choice,
                    r.preference,
                    r.left_clip_id,
                    r.right_clip_id,
                    r.clip_a_id,
                    r.clip_b_id,
                    r.a_sha,
                    r.b_sha,
                    f"{r.a_start}-{r.a_end}",
                    f"{r.b_start}-{r.b_end}",
                    r.task,
                    r.a_seed,
                    r.b_seed,
                    r.camera,
                    r.a_ckpt,
                    r.b_ckpt,
                    r.answer_ms,
                    r.pair_created_at,
                    r.created_at,
                    r.final_at,
                    r.undone_at,
                ),
                strict=True,
            )
        )


def to_jsonl(rows) -> Iterator[bytes]:
    for row in rows:
        yield (json.dumps(row) + "\n").encode()


def to_parquet(rows: list[dict]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(
        [
            (name, pa.float64())
            if name in ("pair_score", "pair_uncertainty", "pair_created_at", "created_at")
            or name in ("final_at", "undone_at")
            else (name, pa.bool_())
            if name == "gold"
            else (name, pa.int64())
            if name.endswith("_id") or name in ("pair_round", "answer_ms", "seed_a", "seed_b")
            else (name, pa.string())
            for name in EXPORT_FIELDS
        ]
    )
    table = pa.Table.from_pylist(rows, schema=schema)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()
