"""The pair queue: leasing pairs to annotators, accepting labels, undo, and the agent's feed.

Every state change is one write transaction whose guards are conditional UPDATEs
(compare-and-set on the row), so the rules hold with concurrent annotators on SQLite and on
PostgreSQL, in one worker process or several:

- a label slot is held by at most one annotator (`_claim`);
- an experiment never accepts more labels than its budget (`_spend_budget`);
- a submission id is one label, however often it is sent (unique constraint + re-read).
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass

from sqlalchemy import Connection, and_, case, exists, func, or_, select, update

from backend.models import Annotator, Clip, Experiment, Label, Lease, Pair

OPEN_PAIR = ("pending", "leased")
_UNDO_MARGIN_S = 0.5  # undo closes this long before a label becomes final: no race with the feed
_CLAIM_TRIES = 8


class ConflictError(Exception):
    """The request is valid but the state forbids it (HTTP 409)."""


class NotFoundError(Exception):
    """HTTP 404."""


@dataclass(frozen=True)
class Held:
    lease_id: int
    pair_id: int
    expires: float
    swapped: bool


def _held_leases(conn: Connection, annotator_id: int, now: float) -> list[Held]:
    rows = conn.execute(
        select(Lease.id, Lease.pair_id, Lease.lease_expires, Lease.swapped)
        .join(Pair, Pair.id == Lease.pair_id)
        .join(Experiment, Experiment.id == Pair.experiment_id)
        .where(
            Lease.annotator_id == annotator_id,
            Lease.label_id.is_(None),
            Lease.lease_expires > now,
            Pair.status.in_(OPEN_PAIR),
            Experiment.status == "running",
        )
        .order_by(Lease.leased_at, Lease.id)
    ).all()
    return [Held(r.id, r.pair_id, r.lease_expires, r.swapped) for r in rows]


def _slot_is_free(now: float):
    return and_(
        Lease.label_id.is_(None), or_(Lease.annotator_id.is_(None), Lease.lease_expires <= now)
    )


def _claim(conn: Connection, lease_id: int, annotator_id: int, now: float, seconds: float):
    """Take one free slot (compare-and-set). True when this call got it."""
    swapped = random.random() < 0.5
    result = conn.execute(
        update(Lease)
        .where(Lease.id == lease_id, _slot_is_free(now))
        .values(
            annotator_id=annotator_id,
            leased_at=now,
            lease_expires=now + seconds,
            swapped=swapped,
        )
    )
    if result.rowcount != 1:
        return None
    conn.execute(
        update(Pair)
        .where(Pair.id == select(Lease.pair_id).where(Lease.id == lease_id).scalar_subquery())
        .where(Pair.status == "pending")
        .values(status="leased")
    )
    return now + seconds, swapped


def _mine_on_pair(annotator_id: int, now: float):
    """This annotator already answered the pair or holds one of its slots."""
    mine = Lease.__table__.alias("mine")
    return exists().where(
        mine.c.pair_id == Pair.id,
        mine.c.annotator_id == annotator_id,
        or_(mine.c.label_id.is_not(None), mine.c.lease_expires > now),
    )


def next_pair(
    conn: Connection,
    annotator_id: int,
    *,
    exclude: list[int],
    experiment_id: int | None,
    lease_seconds: float,
    max_leases: int,
) -> tuple[str, Held | None]:
    """The pair an annotator should answer next: one it already holds (so a reload shows the
    same pair), else the free slot of the highest-scored open pair. Returns (state, lease)."""
    now = time.time()
    held = _held_leases(conn, annotator_id, now)
    for lease in held:
        if lease.pair_id not in exclude and (
            experiment_id is None or _experiment_of(conn, lease.pair_id) == experiment_id
        ):
            return "pair", lease
    if len(held) >= max_leases:
        return "too_many_leases", None

    skip_experiments: set[int] = set()
    for _ in range(_CLAIM_TRIES):
        query = (
            select(Lease.id, Pair.id.label("pair_id"), Experiment.id.label("experiment_id"))
            .join(Pair, Pair.id == Lease.pair_id)
            .join(Experiment, Experiment.id == Pair.experiment_id)
            .where(
                Experiment.status == "running",
                Experiment.labels_count < Experiment.budget,
                Pair.status.in_(OPEN_PAIR),
                _slot_is_free(now),
                ~_mine_on_pair(annotator_id, now),
            )
            .order_by(Pair.score.desc(), Pair.id, Lease.slot)
            .limit(1)
        )
        if exclude:
            query = query.where(Pair.id.not_in(exclude))
        if experiment_id is not None:
            query = query.where(Experiment.id == experiment_id)
        if skip_experiments:
            query = query.where(Experiment.id.not_in(skip_experiments))
        row = conn.execute(query).first()
        if row is None:
            break
        if not _budget_left_for_lease(conn, row.experiment_id, annotator_id, now):
            skip_experiments.add(row.experiment_id)
            continue
        got = _claim(conn, row.id, annotator_id, now, lease_seconds)
        if got is not None:
            return "pair", Held(row.id, row.pair_id, *got)
    return _idle_state(conn, experiment_id), None


def _experiment_of(conn: Connection, pair_id: int) -> int:
    return conn.execute(select(Pair.experiment_id).where(Pair.id == pair_id)).scalar_one()


def _budget_left_for_lease(conn: Connection, experiment_id: int, annotator_id: int, now: float):
    """Hand out no more open leases than the budget has labels left, so nobody answers a pair
    whose label the budget would refuse."""
    budget, spent = conn.execute(
        select(Experiment.budget, Experiment.labels_count).where(Experiment.id == experiment_id)
    ).one()
    left = budget - spent
    if left > 1000:
        return True
    active = conn.execute(
        select(func.count())
        .select_from(Lease)
        .join(Pair, Pair.id == Lease.pair_id)
        .where(
            Pair.experiment_id == experiment_id,
            Pair.status.in_(OPEN_PAIR),
            Lease.label_id.is_(None),
            Lease.lease_expires > now,
            Lease.annotator_id != annotator_id,
        )
    ).scalar_one()
    return active < left


def _idle_state(conn: Connection, experiment_id: int | None) -> str:
    query = select(func.count()).select_from(Experiment).where(Experiment.status == "running")
    if experiment_id is not None:
        query = query.where(Experiment.id == experiment_id)
    running = conn.execute(query).scalar_one()
    open_budget = conn.execute(query.where(Experiment.labels_count < Experiment.budget))
    if running and open_budget.scalar_one() == 0:
        return "budget_reached"
    return "waiting"


def lease_for_undo(conn: Connection, lease_id: int) -> Held:
    row = conn.execute(
        select(Lease.id, Lease.pair_id, Lease.lease_expires, Lease.swapped).where(
            Lease.id == lease_id
        )
    ).one()
    return Held(row.id, row.pair_id, row.lease_expires, row.swapped)


# --- labels ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Submission:
    submission_id: str
    pair_id: int
    choice: str
    left_clip_id: int
    answer_ms: int | None


def _preference(choice: str, left_is_a: bool) -> str:
    if choice in ("equal", "skip"):
        return choice
    return "a" if (choice == "left") == left_is_a else "b"


def _existing(conn: Connection, annotator_id: int, submission_id: str):
    return conn.execute(
        select(Label).where(
            Label.annotator_id == annotator_id, Label.submission_id == submission_id
        )
    ).first()


def submit_label(
    conn: Connection,
    annotator_id: int,
    sub: Submission,
    *,
    undo_window: float,
    lease_seconds: float,
) -> tuple[object, bool]:
    """Accept one label. Returns (label row, duplicate). Raises ConflictError or NotFoundError."""
    old = _existing(conn, annotator_id, sub.submission_id)
    if old is not None:
        return _same_or_conflict(old, sub), True

    pair = conn.execute(
        select(Pair.id, Pair.experiment_id, Pair.clip_a_id, Pair.clip_b_id, Pair.status).where(
            Pair.id == sub.pair_id
        )
    ).first()
    if pair is None:
        raise NotFoundError(f"There is no pair {sub.pair_id}.")
    if sub.left_clip_id not in (pair.clip_a_id, pair.clip_b_id):
        raise ConflictError(
            f"Clip {sub.left_clip_id} is not one of pair {pair.id}'s clips "
            f"({pair.clip_a_id}, {pair.clip_b_id})."
        )
    if pair.status == "retired":
        raise ConflictError(
            "The agent retired this pair before your answer arrived; it was not used."
        )
    answered = conn.execute(
        select(Label.id).where(
            Label.pair_id == pair.id, Label.annotator_id == annotator_id, Label.undone_at.is_(None)
        )
    ).first()
    if answered is not None:
        raise ConflictError(
            f"You already answered pair {pair.id} (label {answered.id}) with a different "
            "submission; undo that label first to change your answer."
        )
    now = time.time()
    lease_id = _lease_for_label(conn, pair.id, annotator_id, now, lease_seconds)
    if not _spend_budget(conn, pair.experiment_id):
        raise ConflictError(
            "This experiment has reached its label budget; your answer was not used."
        )

    left_is_a = sub.left_clip_id == pair.clip_a_id
    values = dict(
        experiment_id=pair.experiment_id,
        pair_id=pair.id,
        annotator_id=annotator_id,
        submission_id=sub.submission_id,
        choice=sub.choice,
        left_clip_id=sub.left_clip_id,
        right_clip_id=pair.clip_b_id if left_is_a else pair.clip_a_id,
        preference=_preference(sub.choice, left_is_a),
        answer_ms=sub.answer_ms,
        created_at=now,
        final_at=now + undo_window,
        undone_at=None,
    )
    # A concurrent duplicate of this submission id fails here on the unique constraint; the
    # caller then retries the whole transaction, which finds the winner in `_existing`.
    label_id = conn.execute(Label.__table__.insert().values(**values)).inserted_primary_key[0]
    done = conn.execute(
        update(Lease)
        .where(Lease.id == lease_id, Lease.label_id.is_(None))
        .values(label_id=label_id, annotator_id=annotator_id)
    )
    if done.rowcount != 1:  # pragma: no cover - guarded by _lease_for_label in this transaction
        raise ConflictError("This pair's slot was taken meanwhile; please fetch the next pair.")
    conn.execute(
        update(Pair)
        .where(Pair.id == pair.id)
        .values(
            labels_count=Pair.labels_count + 1,
            status=case(
                (Pair.labels_count + 1 >= Pair.labels_needed, "labelled"), else_=Pair.status
            ),
        )
    )
    return conn.execute(select(Label).where(Label.id == label_id)).one(), False


def _same_or_conflict(old, sub: Submission):
    if (old.pair_id, old.choice, old.left_clip_id) != (sub.pair_id, sub.choice, sub.left_clip_id):
        raise ConflictError(
            f"Submission id {sub.submission_id!r} was already used for a different answer "
            f"(label {old.id}); a new answer needs a new submission id."
        )
    return old


def _lease_for_label(conn, pair_id: int, annotator_id: int, now: float, seconds: float) -> int:
    """The slot this label fills: the annotator's own lease on the pair (even if it ran out,
    as long as nobody else took it), else any free slot of the pair."""
    mine = conn.execute(
        select(Lease.id).where(
            Lease.pair_id == pair_id, Lease.annotator_id == annotator_id, Lease.label_id.is_(None)
        )
    ).first()
    if mine is not None:
        return mine.id
    free = conn.execute(
        select(Lease.id).where(Lease.pair_id == pair_id, _slot_is_free(now)).order_by(Lease.slot)
    ).all()
    for row in free:
        if _claim(conn, row.id, annotator_id, now, seconds) is not None:
            return row.id
    raise ConflictError(
        "Your lease on this pair ran out and the pair went to another annotator "
        "(or already has all its labels); your answer was not used."
    )


def _spend_budget(conn: Connection, experiment_id: int) -> bool:
    result = conn.execute(
        update(Experiment)
        .where(
            Experiment.id == experiment_id,
            Experiment.labels_count < Experiment.budget,
            Experiment.status != "finished",
        )
        .values(labels_count=Experiment.labels_count + 1)
    )
    return result.rowcount == 1


def undo_label(
    conn: Connection, annotator_id: int, label_id: int | None, *, lease_seconds: float
) -> tuple[object, int | None]:
    """Undo a label within its window. The row stays (with `undone_at`); the budget gets the
    label back and the annotator keeps the pair's slot to answer again. Returns (label, lease)."""
    now = time.time()
    query = select(Label).where(Label.annotator_id == annotator_id, Label.undone_at.is_(None))
    if label_id is not None:
        query = query.where(Label.id == label_id)
    label = conn.execute(query.order_by(Label.id.desc()).limit(1)).first()
    if label is None:
        raise NotFoundError("There is no label of yours to undo.")
    if now >= label.final_at - _UNDO_MARGIN_S:
        raise ConflictError(
            f"Label {label.id} can no longer be undone: its undo window has passed."
        )
    marked = conn.execute(
        update(Label).where(Label.id == label.id, Label.undone_at.is_(None)).values(undone_at=now)
    )
    if marked.rowcount != 1:  # pragma: no cover - same transaction
        raise ConflictError(f"Label {label.id} was undone already.")
    conn.execute(
        update(Experiment)
        .where(Experiment.id == label.experiment_id)
        .values(labels_count=Experiment.labels_count - 1)
    )
    conn.execute(
        update(Pair)
        .where(Pair.id == label.pair_id)
        .values(
            labels_count=Pair.labels_count - 1,
            status=case((Pair.status == "retired", "retired"), else_="leased"),
        )
    )
    lease = conn.execute(select(Lease.id).where(Lease.label_id == label.id)).scalar_one_or_none()
    if lease is not None:
        conn.execute(
            update(Lease)
            .where(Lease.id == lease)
            .values(label_id=None, leased_at=now, lease_expires=now + lease_seconds)
        )
    undone = conn.execute(select(Label).where(Label.id == label.id)).one()
    return undone, lease


# --- the agent's feed -----------------------------------------------------------------------


def feed(conn: Connection, experiment_id: int, after: int, limit: int):
    """Final labels after `after`, in id order, stopping at the first label still inside its
    undo window (so the cursor never passes a label the agent has not seen). Undone labels are
    passed over. Returns (rows, cursor, held back, when the first held-back one is final)."""
    now = time.time()
    rows = conn.execute(
        select(
            Label.id,
            Label.pair_id,
            Pair.key.label("pair_key"),
            Label.preference,
            Label.annotator_id,
            Annotator.role.label("annotator_role"),
            Label.created_at,
            Label.final_at,
            Label.undone_at,
        )
        .join(Pair, Pair.id == Label.pair_id)
        .join(Annotator, Annotator.id == Label.annotator_id)
        .where(Label.experiment_id == experiment_id, Label.id > after)
        .order_by(Label.id)
        .limit(limit)
    ).all()
    out, cursor, waiting, next_final = [], after, 0, None
    for i, row in enumerate(rows):
        if row.undone_at is not None:  # undone is final too: pass over it
            cursor = row.id
            continue
        if row.final_at > now:
            waiting = sum(1 for r in rows[i:] if r.undone_at is None)
            next_final = row.final_at
            break
        out.append(row)
        cursor = row.id
    return out, cursor, waiting, next_final


def clip_rows(conn: Connection, clip_ids: list[int]):
    rows = conn.execute(select(Clip).where(Clip.id.in_(clip_ids))).all()
    return {row.id: row for row in rows}
