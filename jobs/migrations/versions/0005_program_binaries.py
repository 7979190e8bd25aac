"""Compiled program binaries shared between hosts; a worker's prewarm state.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Spelled out here (not imported from jobs.schema) so this migration never changes.
Time = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "program_binaries",
        sa.Column("key", sa.String(64), primary_key=True),
        sa.Column("device", sa.String(255), nullable=False),
        sa.Column("driver", sa.Text, nullable=False),
        sa.Column("source_sha256", sa.String(64), nullable=False),
        sa.Column("options", sa.Text, nullable=False),
        sa.Column("binary", sa.LargeBinary, nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("created", Time, nullable=False),
    )
    with op.batch_alter_table("workers") as batch:
        batch.add_column(sa.Column("prewarm", sa.JSON))


def downgrade() -> None:
    with op.batch_alter_table("workers") as batch:
        batch.drop_column("prewarm")
    op.drop_table("program_binaries")
