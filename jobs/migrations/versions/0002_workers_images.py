"""The worker registry and images stored in the database.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Spelled out here (not imported from jobs.schema) so this migration never changes.
Time = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "workers",
        sa.Column("id", sa.String(255), primary_key=True),
        sa.Column("host", sa.String(255), nullable=False),
        sa.Column("pid", sa.Integer, nullable=False),
        sa.Column("device", sa.String(255)),
        sa.Column("started_at", Time, nullable=False),
        sa.Column("last_heartbeat", Time, nullable=False),
        sa.Column("lease_expires_at", Time, nullable=False),
        sa.Column("current_job", sa.String(32)),
        sa.Column("jobs_done", sa.Integer, nullable=False, server_default="0"),
        sa.Column("state", sa.String(16), nullable=False),
        sa.CheckConstraint("state IN ('active', 'lost', 'stopped')", name="ck_workers_state"),
    )
    op.create_index("ix_workers_state", "workers", ["state", "lease_expires_at"])
    op.create_table(
        "images",
        sa.Column("image_key", sa.String(128), primary_key=True),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False),
        sa.Column("format", sa.String(8), nullable=False),
        sa.Column("bytes", sa.LargeBinary, nullable=False),
        sa.Column("created_at", Time, nullable=False),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name="fk_images_job_id", ondelete="CASCADE"
        ),
    )
    op.create_index("ix_images_job_id", "images", ["job_id"])
    if op.get_bind().dialect.name == "postgresql":
        # EXR is compressed already: store it out of line without trying again.
        op.execute("ALTER TABLE images ALTER COLUMN bytes SET STORAGE EXTERNAL")


def downgrade() -> None:
    op.drop_index("ix_images_job_id", table_name="images")
    op.drop_table("images")
    op.drop_index("ix_workers_state", table_name="workers")
    op.drop_table("workers")
