"""A job's back-off time (``jobs.not_before``) and a worker's health (``workers.problem``).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Spelled out here (not imported from jobs.schema) so this migration never changes.
Time = sa.DateTime(timezone=True)


def upgrade() -> None:
    # batch: SQLite cannot ALTER a table's columns in place (drop, in downgrade).
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("not_before", Time))
    with op.batch_alter_table("workers") as batch:
        batch.add_column(sa.Column("problem", sa.Text))


def downgrade() -> None:
    with op.batch_alter_table("workers") as batch:
        batch.drop_column("problem")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("not_before")
