"""The schema, as SQLAlchemy 2 tables. Alembic migrations in `migrations/` own the real schema;
`tests/backend/test_migrations.py` checks that the two agree.

Times are Unix seconds (float, UTC) in every table: one representation on SQLite and
PostgreSQL alike, compared and indexed as numbers.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

ROLES = ("agent", "annotator", "teacher", "researcher")
EXPERIMENT_STATUSES = ("running", "paused", "finished")
PAIR_STATUSES = ("pending", "leased", "labelled", "retired")
# What the annotator pressed, in screen terms.
CHOICES = ("left", "right", "equal", "skip")
# The same answer in the pair's own terms (clip a = the pair's first clip).
PREFERENCES = ("a", "b", "equal", "skip")


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Annotator(Base):
    """An account: a person, a scripted teacher, an agent worker or a researcher."""

    __tablename__ = "annotators"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    # SHA-256 of the token: tokens are 256-bit random strings, so a fast hash is enough
    # (no dictionary to attack) and keeps every request's check under a microsecond.
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[float] = mapped_column(Float)


class Experiment(Base):
    """One agent run collecting preferences for one task."""

    __tablename__ = "experiments"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    owner_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"))
    task: Mapped[str] = mapped_column(String(64))
    method: Mapped[str] = mapped_column(String(64))
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    budget: Mapped[int] = mapped_column(Integer)
    # Labels wanted per pair (1: every pair goes to one annotator).
    redundancy: Mapped[int] = mapped_column(Integer, default=1)
    # Share of pairs made gold: one more slot, reserved for the teacher role, whose answer
    # then scores the people who answered the same pair.
    gold_fraction: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    description: Mapped[str] = mapped_column(Text, default="")
    status: Mapped[str] = mapped_column(String(16), default="running")
    # Accepted, not undone labels; the budget check updates it atomically.
    labels_count: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[float] = mapped_column(Float)


class Clip(Base):
    """A rendered segment, stored once per experiment under its SHA-256."""

    __tablename__ = "clips"
    __table_args__ = (UniqueConstraint("experiment_id", "sha256"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id"), index=True)
    sha256: Mapped[str] = mapped_column(String(64))
    path: Mapped[str] = mapped_column(String(256))  # relative to the clip directory
    content_type: Mapped[str] = mapped_column(String(32))
    size_bytes: Mapped[int] = mapped_column(Integer)
    duration_s: Mapped[float] = mapped_column(Float)
    frame_count: Mapped[int] = mapped_column(Integer)
    fps: Mapped[float] = mapped_column(Float)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    codec: Mapped[str] = mapped_column(String(16))
    # Provenance.
    task: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int | None] = mapped_column(Integer, nullable=True)
    env_step_start: Mapped[int] = mapped_column(Integer)
    env_step_end: Mapped[int] = mapped_column(Integer)
    camera: Mapped[str | None] = mapped_column(String(64), nullable=True)
    checkpoint: Mapped[str | None] = mapped_column(String(256), nullable=True)
    created_at: Mapped[float] = mapped_column(Float)


class ClipOracle(Base):
    """The environment's true return of a clip's segment: readable by the teacher role only."""

    __tablename__ = "clip_oracle"
    clip_id: Mapped[int] = mapped_column(ForeignKey("clips.id"), primary_key=True)
    true_return: Mapped[float] = mapped_column(Float)
    success: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    # The true reward at each step of the segment (myopic teachers weigh later steps more).
    rewards: Mapped[list[float] | None] = mapped_column(JSON, nullable=True)


class Pair(Base):
    """Two clips the agent wants compared."""

    __tablename__ = "pairs"
    __table_args__ = (
        UniqueConstraint("experiment_id", "key"),
        # The queue: open pairs by score. Partial, so the walk for the next pair never passes
        # over the (many) pairs already labelled or retired.
        Index(
            "ix_pairs_open",
            text("score DESC"),
            "id",
            sqlite_where=text("status IN ('pending', 'leased')"),
            postgresql_where=text("status IN ('pending', 'leased')"),
        ),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id"), index=True)
    # The agent's own name for the pair: creating a pair twice with one key is one pair.
    key: Mapped[str] = mapped_column(String(64))
    clip_a_id: Mapped[int] = mapped_column(ForeignKey("clips.id"))
    clip_b_id: Mapped[int] = mapped_column(ForeignKey("clips.id"))
    score: Mapped[float] = mapped_column(Float)
    uncertainty: Mapped[float | None] = mapped_column(Float, nullable=True)
    round: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # A gold pair's last slot (slot labels_needed - 1) is the teacher's; the others are people's.
    gold: Mapped[bool] = mapped_column(Boolean, default=False)
    status: Mapped[str] = mapped_column(String(16), default="pending")
    labels_needed: Mapped[int] = mapped_column(Integer, default=1)
    labels_count: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[float] = mapped_column(Float)
    retired_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class Lease(Base):
    """One label slot of a pair (a pair has `labels_needed` of them).

    A slot is free when it holds no label and no unexpired lease. Taking one is a single
    conditional UPDATE (compare-and-set), so two annotators can never hold the same slot, on
    SQLite or PostgreSQL, with one worker or several.
    """

    __tablename__ = "leases"
    __table_args__ = (
        UniqueConstraint("pair_id", "slot"),
        Index("ix_leases_free", "label_id", "lease_expires"),
        Index("ix_leases_holder", "annotator_id", "label_id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    pair_id: Mapped[int] = mapped_column(ForeignKey("pairs.id"))
    slot: Mapped[int] = mapped_column(Integer)
    annotator_id: Mapped[int | None] = mapped_column(ForeignKey("annotators.id"), nullable=True)
    leased_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    lease_expires: Mapped[float] = mapped_column(Float, default=0.0)
    # Whether the annotator saw clip b on the left (drawn at random per lease).
    swapped: Mapped[bool] = mapped_column(Boolean, default=False)
    label_id: Mapped[int | None] = mapped_column(ForeignKey("labels.id"), nullable=True)


class Label(Base):
    """One accepted answer. Rows are never deleted or rewritten; an undo sets `undone_at`."""

    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("annotator_id", "submission_id"),
        Index("ix_labels_feed", "experiment_id", "id"),
        Index("ix_labels_pair", "pair_id", "annotator_id"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id"))
    pair_id: Mapped[int] = mapped_column(ForeignKey("pairs.id"))
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id"))
    # The client's id for this submission: sending it again returns the same label.
    submission_id: Mapped[str] = mapped_column(String(64))
    choice: Mapped[str] = mapped_column(String(8))
    left_clip_id: Mapped[int] = mapped_column(ForeignKey("clips.id"))
    right_clip_id: Mapped[int] = mapped_column(ForeignKey("clips.id"))
    preference: Mapped[str] = mapped_column(String(8))
    answer_ms: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[float] = mapped_column(Float)
    # After this time the label can no longer be undone and the agent may read it.
    final_at: Mapped[float] = mapped_column(Float)
    undone_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class Metric(Base):
    """A record of the agent's training metrics (success, reward accuracy, β values, ...)."""

    __tablename__ = "metrics"
    __table_args__ = (Index("ix_metrics_series", "experiment_id", "env_step"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id"))
    env_step: Mapped[int] = mapped_column(Integer)
    data: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[float] = mapped_column(Float)
