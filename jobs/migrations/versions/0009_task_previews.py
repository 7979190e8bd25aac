"""tasks.preview (a running task's live preview, jobs.preview) and jobs.frames_total,
jobs.frames_done (a many-frame job's frames, in its JSON).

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
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("frames_total", sa.Integer, nullable=False, server_default="0"))
        batch.add_column(sa.Column("frames_done", sa.Integer, nullable=False, server_default="0"))
    # Count the frames of the jobs there are: a frame's final task is its untiled
    # render or its assembly.
    final = (
        "tasks.job_id = jobs.id AND tasks.frame IS NOT NULL"
        " AND (tasks.kind = 'assemble' OR tasks.y0 IS NULL)"
    )
    op.execute(
        f"UPDATE jobs SET frames_total = (SELECT count(*) FROM tasks WHERE {final}), "
        f"frames_done = (SELECT count(*) FROM tasks WHERE {final} AND tasks.status = 'succeeded')"
    )


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("frames_done")
        batch.drop_column("frames_total")
    with op.batch_alter_table("tasks") as batch:
        batch.drop_column("preview")
