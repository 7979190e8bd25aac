"""Farm controls: a job's name, labels and required tags; a worker's tags.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # batch: SQLite cannot ALTER a table's columns in place (drop, in downgrade).
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("name", sa.String(200)))
        batch.add_column(sa.Column("labels", sa.JSON))
        batch.add_column(sa.Column("requires", sa.String(600), nullable=False, server_default=""))
    with op.batch_alter_table("workers") as batch:
        batch.add_column(sa.Column("tags", sa.String(600), nullable=False, server_default=""))


def downgrade() -> None:
    with op.batch_alter_table("workers") as batch:
        batch.drop_column("tags")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("requires")
        batch.drop_column("labels")
        batch.drop_column("name")
