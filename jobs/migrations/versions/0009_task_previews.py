"""tasks.preview: a running task's live preview (jobs.preview).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("tasks") as batch:
        batch.add_column(sa.Column("preview", sa.LargeBinary))


def downgrade() -> None:
    with op.batch_alter_table("tasks") as batch:
        batch.drop_column("preview")
