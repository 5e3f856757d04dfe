"""The pair queue: leasing pairs to annotators, accepting labels, undo, and the agent's feed.

Every state change is one write transaction whose guards are conditional UPDATEs
(compare-and-set on the row), so the rules hold with concurrent annotators on SQLite and on
PostgreSQL, in one worker process or several:

- a label slot is held by at most one annotator (`_claim`);
- an experiment never accepts more labels than its budget (`_SPEND_BUDGET`);
- a submission id is one label, however often it is sent (unique constraint + re-read).

The statements on these hot paths are written once, as portable SQL text, rather than built
per request with SQLAlchemy's expression language: building and cache-keying expressions cost
about ten times more than SQLite's work (docs/benchmarks.md, "Labeling service under load").
"""

from __future__ import annotations

import random
import time
from collections import namedtuple
from dataclasses import dataclass

from sqlalchemy import Connection, bindparam, text

OPEN_PAIR = ("pending", "leased")
_UNDO_MARGIN_S = 0.5  # undo closes this long before a label becomes final: no race with the feed
_CLAIM_TRIES = 8
_CHECK_ACTIVE_LEASES_BELOW = 1000  # budget left under which open leases are counted first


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


# --- running the statements -----------------------------------------------------------------


_ROW_CLASSES: dict[tuple[str, ...], type] = {}


class _RawResult:
    """The few result methods this module uses, over a plain sqlite3 cursor."""

    __slots__ = ("_cursor", "_row")

    def __init__(self, cursor) -> None:
        self._cursor = cursor
        names = tuple(d[0] for d in cursor.description) if cursor.description else ()
        row = _ROW_CLASSES.get(names)
        if row is None and names:
            row = _ROW_CLASSES[names] = namedtuple("Row", names, rename=True)
        self._row = row

    @property
    def rowcount(self) -> int:
        return self._cursor.rowcount

    def first(self):
        r = self._cursor.fetchone()
        return None if r is None else self._row._make(r)

    def one(self):
        r = self.first()
        if r is None:
            raise LookupError("the query returned no row")
        return r

    def all(self) -> list:
        return [self._row._make(r) for r in self._cursor.fetchall()]

    def scalar(self):
        r = self._cursor.fetchone()
        return None if r is None else r[0]

    def scalar_one(self):
        r = self._cursor.fetchone()
        if r is None:
            raise LookupError("the query returned no row")
        return r[0]

    scalar_one_or_none = scalar


def _run(conn: Connection, statement, params: dict):
    """Execute one of this module's statements. On SQLite, straight on the driver's cursor,
    inside the transaction SQLAlchemy opened: SQLAlchemy's per-statement work cost more than
    SQLite's own here (docs/benchmarks.md). Statements with list parameters, and every
    statement on other databases, go through SQLAlchemy."""
    if conn.dialect.name == "sqlite" and statement not in _EXPANDING:
        return _RawResult(conn.connection.driver_connection.execute(statement.text, params))
    return conn.execute(statement, params)


# --- leasing --------------------------------------------------------------------------------

_HELD = text(
    """
    SELECT s.id, s.pair_id, s.lease_expires, s.swapped, p.experiment_id
    FROM leases s
    JOIN pairs p ON p.id = s.pair_id
    JOIN experiments e ON e.id = p.experiment_id
    WHERE s.annotator_id = :me AND s.label_id IS NULL AND s.lease_expires > :now
      AND p.status IN ('pending', 'leased') AND e.status = 'running'
    ORDER BY s.leased_at, s.id
    """
)

# Which slots a caller may take: a gold pair's last slot is the teacher role's, its other
# slots are people's; every slot of an ordinary pair is anyone's.
_SLOT_FOR_ROLE = "(p.gold = :no OR (s.slot = p.labels_needed - 1) = (:teacher = 1))"

# The highest-scored open pair with a free slot (no label, no unexpired lease) that this
# annotator neither answered nor holds. It walks `ix_pairs_open` in score order and stops at
# the first match. (`+column` keeps SQLite from using an index on that column, which its
# planner would otherwise pick, scanning every lease this annotator ever held.)
_CANDIDATE_SQL = """
    SELECT p.id AS pair_id, e.id AS experiment_id, e.budget - e.labels_count AS budget_left,
      (SELECT s.id FROM leases s
       WHERE s.pair_id = p.id AND s.label_id IS NULL
         AND (s.annotator_id IS NULL OR s.lease_expires <= :now) AND {role}
       ORDER BY s.slot LIMIT 1) AS id
    FROM pairs p
    JOIN experiments e ON e.id = p.experiment_id
    WHERE p.status IN ('pending', 'leased')
      AND e.status = 'running' AND e.labels_count < e.budget
      AND EXISTS (
        SELECT 1 FROM leases s
        WHERE s.pair_id = p.id AND s.label_id IS NULL
          AND (s.annotator_id IS NULL OR s.lease_expires <= :now) AND {role})
      AND (:gold_only = 0 OR p.gold = :yes)
      AND NOT EXISTS (
        SELECT 1 FROM leases mine
        WHERE mine.pair_id = p.id AND +mine.annotator_id = :me
          AND (mine.label_id IS NOT NULL OR mine.lease_expires > :now))
      AND p.id NOT IN :exclude AND e.id NOT IN :skip {only}
    ORDER BY p.score DESC, p.id
    LIMIT 1
"""
_CANDIDATE = {
    only: text(_CANDIDATE_SQL.format(only=sql, role=_SLOT_FOR_ROLE)).bindparams(
        bindparam("exclude", expanding=True), bindparam("skip", expanding=True)
    )
    for only, sql in ((False, ""), (True, "AND e.id = :experiment"))
}

_EXPANDING = set(_CANDIDATE.values())

_CLAIM = text(
    """
    UPDATE leases SET annotator_id = :me, leased_at = :now, lease_expires = :expires,
                      swapped = :swapped
    WHERE id = :lease AND label_id IS NULL AND (annotator_id IS NULL OR lease_expires <= :now)
    """
)
_MARK_LEASED = text("UPDATE pairs SET status = 'leased' WHERE id = :pair AND status = 'pending'")
_ACTIVE_LEASES = text(
    """
    SELECT count(*) AS active FROM leases s JOIN pairs p ON p.id = s.pair_id
    WHERE p.experiment_id = :experiment AND p.status IN ('pending', 'leased')
      AND s.label_id IS NULL AND s.lease_expires > :now AND s.annotator_id <> :me
    """
)
_RUNNING = text(
    """
    SELECT count(*) AS running, coalesce(sum(CASE WHEN labels_count < budget THEN 1 ELSE 0 END), 0)
           AS open_budget
    FROM experiments WHERE status = 'running' AND (id = :experiment OR :any_experiment = 1)
    """
)


def _claim(conn: Connection, lease_id: int, pair_id: int, me: int, now: float, seconds: float):
    """Take one free slot (compare-and-set). Returns the lease, or None if another got it."""
    swapped = random.random() < 0.5
    got = _run(
        conn,
        _CLAIM,
        dict(me=me, now=now, expires=now + seconds, swapped=swapped, lease=lease_id),
    )
    if got.rowcount != 1:
        return None
    _run(conn, _MARK_LEASED, dict(pair=pair_id))
    return Held(lease_id, pair_id, now + seconds, swapped)


def next_pair(
    conn: Connection,
    annotator_id: int,
    *,
    exclude: list[int],
    experiment_id: int | None,
    lease_seconds: float,
    max_leases: int,
    teacher: bool = False,
    gold_only: bool = False,
) -> tuple[str, Held | None]:
    """The pair an annotator should answer next: one it already holds (so a reload shows the
    same pair), else the free slot of the highest-scored open pair. Returns (state, lease)."""
    now = time.time()
    held = _run(conn, _HELD, dict(me=annotator_id, now=now)).all()
    for row in held:
        if row.pair_id not in exclude and experiment_id in (None, row.experiment_id):
            return "pair", Held(row.id, row.pair_id, row.lease_expires, bool(row.swapped))
    if len(held) >= max_leases:
        return "too_many_leases", None

    params = dict(
        me=annotator_id,
        now=now,
        exclude=list(exclude),
        skip=[],
        teacher=int(teacher),
        no=False,
        yes=True,
        gold_only=int(gold_only),
    )
    if experiment_id is not None:
        params["experiment"] = experiment_id
    query = _CANDIDATE[experiment_id is not None]
    for _ in range(_CLAIM_TRIES):
        row = _run(conn, query, params).first()
        if row is None:
            break
        if row.budget_left <= _CHECK_ACTIVE_LEASES_BELOW:
            # Hand out no more open leases than the budget has labels left, so nobody
            # answers a pair whose label the budget would refuse.
            active = _run(
                conn, _ACTIVE_LEASES, dict(experiment=row.experiment_id, now=now, me=annotator_id)
            ).scalar_one()
            if active >= row.budget_left:
                params["skip"] = [*params["skip"], row.experiment_id]
                continue
        got = _claim(conn, row.id, row.pair_id, annotator_id, now, lease_seconds)
        if got is not None:
            return "pair", got
    counts = _run(
        conn,
        _RUNNING,
        dict(experiment=experiment_id or 0, any_experiment=int(experiment_id is None)),
    ).one()
    if counts.running and counts.open_budget == 0:
        return "budget_reached", None
    return "waiting", None


_LEASE = text("SELECT id, pair_id, lease_expires, swapped FROM leases WHERE id = :lease")


def lease_by_id(conn: Connection, lease_id: int) -> Held:
    row = _run(conn, _LEASE, dict(lease=lease_id)).one()
    return Held(row.id, row.pair_id, row.lease_expires, bool(row.swapped))


_PAIR_VIEW = text(
    """
    SELECT p.id, p.status, e.id AS experiment_id, e.name, e.task, e.description,
           a.id AS a_id, a.duration_s AS a_duration, a.frame_count AS a_frames, a.fps AS a_fps,
           a.width AS a_width, a.height AS a_height, a.env_step_start AS a_start,
           a.env_step_end AS a_end,
           b.id AS b_id, b.duration_s AS b_duration, b.frame_count AS b_frames, b.fps AS b_fps,
           b.width AS b_width, b.height AS b_height, b.env_step_start AS b_start,
           b.env_step_end AS b_end
    FROM pairs p
    JOIN experiments e ON e.id = p.experiment_id
    JOIN clips a ON a.id = p.clip_a_id
    JOIN clips b ON b.id = p.clip_b_id
    WHERE p.id = :pair
    """
)


def pair_view_row(conn: Connection, pair_id: int):
    """A pair with its experiment and both clips, in one row (columns a_* and b_*)."""
    return _run(conn, _PAIR_VIEW, dict(pair=pair_id)).one()


# --- labels ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Submission:
    submission_id: str
    pair_id: int
    choice: str
    left_clip_id: int
    answer_ms: int | None


@dataclass(frozen=True)
class LabelRow:
    id: int
    pair_id: int
    submission_id: str
    choice: str
    preference: str
    left_clip_id: int
    right_clip_id: int
    answer_ms: int | None
    created_at: float
    final_at: float
    undone_at: float | None


_LABEL_COLUMNS = (
    "id, pair_id, submission_id, choice, preference, left_clip_id, right_clip_id, answer_ms, "
    "created_at, final_at, undone_at"
)
_BY_ID = text(f"SELECT {_LABEL_COLUMNS} FROM labels WHERE id = :label")
_PAIR_FOR_LABEL = text(
    """
    SELECT p.id, p.experiment_id, p.clip_a_id, p.clip_b_id, p.status,
      (SELECT l.id FROM labels l
       WHERE l.annotator_id = :me AND l.submission_id = :sub) AS existing,
      (SELECT l.id FROM labels l
       WHERE l.pair_id = p.id AND l.annotator_id = :me AND l.undone_at IS NULL
       LIMIT 1) AS answered,
      (SELECT s.id FROM leases s
       WHERE s.pair_id = p.id AND s.annotator_id = :me AND s.label_id IS NULL
       LIMIT 1) AS my_lease
    FROM pairs p WHERE p.id = :pair
    """
)
_SUBMISSION_ONLY = text(
    "SELECT id AS existing FROM labels WHERE annotator_id = :me AND submission_id = :sub"
)
_FREE_SLOTS = text(
    f"""
    SELECT s.id FROM leases s JOIN pairs p ON p.id = s.pair_id
    WHERE s.pair_id = :pair AND s.label_id IS NULL
      AND (s.annotator_id IS NULL OR s.lease_expires <= :now) AND {_SLOT_FOR_ROLE}
    ORDER BY s.slot
    """
)
_SPEND_BUDGET = text(
    """
    UPDATE experiments SET labels_count = labels_count + 1
    WHERE id = :experiment AND labels_count < budget AND status <> 'finished'
    """
)
_INSERT_LABEL = text(
    """
    INSERT INTO labels (experiment_id, pair_id, annotator_id, submission_id, choice,
                        left_clip_id, right_clip_id, preference, answer_ms, created_at, final_at)
    VALUES (:experiment, :pair, :me, :sub, :choice, :left, :right, :preference, :answer_ms,
            :created, :final)
    RETURNING id
    """
)
_FILL_SLOT = text(
    "UPDATE leases SET label_id = :label, annotator_id = :me WHERE id = :lease AND label_id IS NULL"
)
_COUNT_LABEL = text(
    """
    UPDATE pairs SET labels_count = labels_count + 1,
      status = CASE WHEN labels_count + 1 >= labels_needed THEN 'labelled' ELSE status END
    WHERE id = :pair
    """
)


def _preference(choice: str, left_is_a: bool) -> str:
    if choice in ("equal", "skip"):
        return choice
    return "a" if (choice == "left") == left_is_a else "b"


def submit_label(
    conn: Connection,
    annotator_id: int,
    sub: Submission,
    *,
    undo_window: float,
    lease_seconds: float,
    teacher: bool = False,
) -> tuple[LabelRow, bool]:
    """Accept one label. Returns (label, duplicate). Raises ConflictError or NotFoundError.

    A concurrent duplicate of the same submission id fails the INSERT on the unique
    constraint; the caller retries the whole transaction, which then finds the winner."""
    params = dict(me=annotator_id, sub=sub.submission_id, pair=sub.pair_id)
    pair = _run(conn, _PAIR_FOR_LABEL, params).first()
    existing = pair.existing if pair else _run(conn, _SUBMISSION_ONLY, params).scalar()
    if existing is not None:
        old = _run(conn, _BY_ID, dict(label=existing)).one()
        if (old.pair_id, old.choice, old.left_clip_id) != (
            sub.pair_id,
            sub.choice,
            sub.left_clip_id,
        ):
            raise ConflictError(
                f"Submission id {sub.submission_id!r} was already used for a different answer "
                f"(label {old.id}); a new answer needs a new submission id."
            )
        return LabelRow(*old), True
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
    if pair.answered is not None:
        raise ConflictError(
            f"You already answered pair {pair.id} (label {pair.answered}) with a different "
            "submission; undo that label first to change your answer."
        )
    now = time.time()
    lease_id = pair.my_lease
    if lease_id is None:
        # No slot of this pair is ours (our lease ran out and someone else took it, or we
        # never asked for one): take any free slot, or refuse.
        free = dict(pair=pair.id, now=now, teacher=int(teacher), no=False)
        for row in _run(conn, _FREE_SLOTS, free).all():
            if _claim(conn, row.id, pair.id, annotator_id, now, lease_seconds) is not None:
                lease_id = row.id
                break
        else:
            raise ConflictError(
                "Your lease on this pair ran out and the pair went to another annotator "
                "(or already has all its labels); your answer was not used."
            )
    if _run(conn, _SPEND_BUDGET, dict(experiment=pair.experiment_id)).rowcount != 1:
        raise ConflictError(
            "This experiment has reached its label budget; your answer was not used."
        )
    left_is_a = sub.left_clip_id == pair.clip_a_id
    right = pair.clip_b_id if left_is_a else pair.clip_a_id
    preference = _preference(sub.choice, left_is_a)
    label_id = _run(
        conn,
        _INSERT_LABEL,
        dict(
            experiment=pair.experiment_id,
            pair=pair.id,
            me=annotator_id,
            sub=sub.submission_id,
            choice=sub.choice,
            left=sub.left_clip_id,
            right=right,
            preference=preference,
            answer_ms=sub.answer_ms,
            created=now,
            final=now + undo_window,
        ),
    ).scalar_one()
    filled = _run(conn, _FILL_SLOT, dict(label=label_id, me=annotator_id, lease=lease_id))
    if filled.rowcount != 1:  # pragma: no cover - the slot is ours within this transaction
        raise ConflictError("This pair's slot was taken meanwhile; please fetch the next pair.")
    _run(conn, _COUNT_LABEL, dict(pair=pair.id))
    label = LabelRow(
        label_id,
        pair.id,
        sub.submission_id,
        sub.choice,
        preference,
        sub.left_clip_id,
        right,
        sub.answer_ms,
        now,
        now + undo_window,
        None,
    )
    return label, False


_LAST_LABEL = text(
    f"""
    SELECT {_LABEL_COLUMNS}, experiment_id FROM labels
    WHERE annotator_id = :me AND undone_at IS NULL AND (id = :label OR :any_label = 1)
    ORDER BY id DESC LIMIT 1
    """
)
_MARK_UNDONE = text("UPDATE labels SET undone_at = :now WHERE id = :label AND undone_at IS NULL")
_REFUND = text("UPDATE experiments SET labels_count = labels_count - 1 WHERE id = :experiment")
_UNCOUNT = text(
    """
    UPDATE pairs SET labels_count = labels_count - 1,
      status = CASE WHEN status = 'retired' THEN 'retired' ELSE 'leased' END
    WHERE id = :pair
    """
)
_REOPEN_SLOT = text(
    """
    UPDATE leases SET label_id = NULL, leased_at = :now, lease_expires = :expires
    WHERE label_id = :label
    RETURNING id
    """
)


def undo_label(
    conn: Connection, annotator_id: int, label_id: int | None, *, lease_seconds: float
) -> tuple[LabelRow, int | None]:
    """Undo a label within its window. The row stays (with `undone_at`); the budget gets the
    label back and the annotator keeps the pair's slot to answer again. Returns (label, lease)."""
    now = time.time()
    row = _run(
        conn,
        _LAST_LABEL,
        dict(me=annotator_id, label=label_id or 0, any_label=int(label_id is None)),
    ).first()
    if row is None:
        raise NotFoundError("There is no label of yours to undo.")
    if now >= row.final_at - _UNDO_MARGIN_S:
        raise ConflictError(f"Label {row.id} can no longer be undone: its undo window has passed.")
    if _run(conn, _MARK_UNDONE, dict(now=now, label=row.id)).rowcount != 1:
        raise ConflictError(f"Label {row.id} was undone already.")  # pragma: no cover
    _run(conn, _REFUND, dict(experiment=row.experiment_id))
    _run(conn, _UNCOUNT, dict(pair=row.pair_id))
    lease = _run(
        conn, _REOPEN_SLOT, dict(now=now, expires=now + lease_seconds, label=row.id)
    ).scalar_one_or_none()
    label = LabelRow(*row[:10], now)
    return label, lease


# --- the agent's feed -----------------------------------------------------------------------

_FEED = text(
    """
    SELECT l.id, l.pair_id, p.key AS pair_key, l.preference, l.annotator_id,
           a.role AS annotator_role, l.created_at, l.final_at, l.undone_at
    FROM labels l
    JOIN pairs p ON p.id = l.pair_id
    JOIN annotators a ON a.id = l.annotator_id
    WHERE l.experiment_id = :experiment AND l.id > :after
    ORDER BY l.id
    LIMIT :limit
    """
)


def feed(conn: Connection, experiment_id: int, after: int, limit: int):
    """Final labels after `after`, in id order, stopping at the first label still inside its
    undo window (so the cursor never passes a label the agent has not seen). Undone labels are
    passed over. Returns (rows, cursor, held back, when the first held-back one is final)."""
    now = time.time()
    rows = _run(conn, _FEED, dict(experiment=experiment_id, after=after, limit=limit)).all()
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
