"""Events (the SSE streams' log), the webhook outbox, and jobs.notify_url.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Spelled out here (not imported from jobs.schema) so this migration never changes.
Time = sa.DateTime(timezone=True)
BigSerial = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("notify_url", sa.String(2048)))
    op.create_table(
        "events",
        sa.Column("id", BigSerial, primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("data", sa.JSON, nullable=False),
        sa.Column("created_at", Time, nullable=False),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name="fk_events_job_id", ondelete="CASCADE"
        ),
    )
    op.create_index("ix_events_job_id", "events", ["job_id", "id"])
    op.create_index("ix_events_created_at", "events", ["created_at"])
    op.create_table(
        "webhook_outbox",
        sa.Column("id", sa.String(40), primary_key=True),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("url", sa.String(2048), nullable=False),
        sa.Column("body", sa.Text, nullable=False),
        sa.Column("created_at", Time, nullable=False),
        sa.Column("next_attempt_at", Time, nullable=False),
        sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
        sa.Column("delivered_at", Time),
        sa.Column("gave_up_at", Time),
        sa.Column("last_error", sa.Text),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name="fk_webhook_outbox_job_id", ondelete="CASCADE"
        ),
    )
    op.create_index(
        "ix_webhook_outbox_due",
        "webhook_outbox",
        ["delivered_at", "gave_up_at", "next_attempt_at"],
    )


def downgrade() -> None:
    op.drop_table("webhook_outbox")
    op.drop_table("events")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("notify_url")
