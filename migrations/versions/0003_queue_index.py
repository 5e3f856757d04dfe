"""the queue index: open pairs by score (partial)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14 06:05:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

OPEN = sa.text("status IN ('pending', 'leased')")


def upgrade() -> None:
    with op.batch_alter_table("pairs", schema=None) as batch_op:
        batch_op.drop_index("ix_pairs_queue")
    op.create_index(
        "ix_pairs_open",
        "pairs",
        [sa.text("score DESC"), "id"],
        sqlite_where=OPEN,
        postgresql_where=OPEN,
    )


def downgrade() -> None:
    op.drop_index("ix_pairs_open", table_name="pairs")
    with op.batch_alter_table("pairs", schema=None) as batch_op:
        batch_op.create_index("ix_pairs_queue", ["status", "score"], unique=False)
