"""Frames and tiles as tasks: the ``tasks`` table, one task per unfinished job.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Spelled out here (not imported from jobs.schema) so this migration never changes.
Time = sa.DateTime(timezone=True)
BigSerial = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
STATUSES = ("queued", "running", "succeeded", "failed", "cancelled", "waiting")


def upgrade() -> None:
    tasks = op.create_table(
        "tasks",
        sa.Column("seq", BigSerial, primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("n", sa.Integer, nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("frame", sa.Integer),
        sa.Column("y0", sa.Integer),
        sa.Column("y1", sa.Integer),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False, server_default="0"),
        sa.Column("claims", sa.Integer, nullable=False, server_default="0"),
        sa.Column("releases", sa.Integer, nullable=False, server_default="0"),
        sa.Column("worker_id", sa.String(255)),
        sa.Column("progress", sa.Float, nullable=False, server_default="0"),
        sa.Column("lease_expires_at", Time),
        sa.Column("not_before", Time),
        sa.Column("started_at", Time),
        sa.Column("finished_at", Time),
        sa.Column("image_key", sa.String(128)),
        sa.Column("stats", sa.JSON),
        sa.Column("error", sa.Text),
        sa.CheckConstraint(
            "status IN (" + ", ".join(f"'{s}'" for s in STATUSES) + ")", name="ck_tasks_status"
        ),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name="fk_tasks_job_id", ondelete="CASCADE"
        ),
        sa.UniqueConstraint("job_id", "n", name="uq_tasks_job_n"),
    )
    op.create_index("ix_tasks_queue", "tasks", ["status", "job_id"])
    op.create_index("ix_tasks_lease", "tasks", ["status", "lease_expires_at"])
    op.create_index("ix_tasks_job_attempt", "tasks", ["job_id", "attempt"])
    # Each unfinished job becomes its one task, in the state (and under the claim) it
    # is in: a running job's worker keeps its lease and its fencing token. Its lost
    # claims so far count against the task's retries as they did against the job's.
    jobs = sa.table(
        "jobs",
        *(sa.column(c) for c in ("id", "status", "attempts", "releases", "worker_id")),
        *(sa.column(c) for c in ("progress", "lease_expires_at", "not_before", "started_at")),
    )
    j = jobs.c
    op.execute(
        tasks.insert().from_select(
            [
                "job_id",
                "n",
                "kind",
                "status",
                "attempt",
                "claims",
                "releases",
                "worker_id",
                "progress",
                "lease_expires_at",
                "not_before",
                "started_at",
            ],
            sa.select(
                j.id,
                sa.literal(0),
                sa.literal("render"),
                j.status,
                j.attempts,
                j.attempts,
                j.releases,
                j.worker_id,
                j.progress,
                j.lease_expires_at,
                j.not_before,
                j.started_at,
            ).where(j.status.in_(["queued", "running"])),
        )  # fmt: skip
    )


def downgrade() -> None:
    op.drop_index("ix_tasks_job_attempt", table_name="tasks")
    op.drop_index("ix_tasks_lease", table_name="tasks")
    op.drop_index("ix_tasks_queue", table_name="tasks")
    op.drop_table("tasks")
