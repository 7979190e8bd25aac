"""The job store's tables, as SQLAlchemy Core metadata.

This is what the code queries; the migrations in ``jobs/migrations/versions`` create
it (they spell the tables out themselves, so that an old migration never changes when
this file does). ``tests/jobs/test_migrations.py`` checks the two agree.

The table *is* the queue: ``status = 'queued'`` rows ordered by priority (highest
first), then ``seq`` (insertion order, i.e. oldest first). ``job_claims`` logs every
claim ever made, one row per ``(job_id, attempt)``. ``workers`` is the registry of
worker processes (one row each, kept up to date by their heartbeats); ``images``
holds the rendered float masters when images live in the database (PostgreSQL:
every API host can then serve every image).
"""

from __future__ import annotations

from datetime import UTC, datetime

import sqlalchemy as sa
from sqlalchemy.types import TypeDecorator

__all__ = [
    "UTCDateTime",
    "asset_chunks",
    "assets",
    "claims",
    "events",
    "images",
    "jobs",
    "metadata",
    "program_binaries",
    "tasks",
    "webhook_outbox",
    "workers",
]


class UTCDateTime(TypeDecorator):
    """A timezone-aware UTC datetime on every backend.

    PostgreSQL stores ``timestamptz``. SQLite has no timestamp type: SQLAlchemy stores
    a fixed-width ISO string, which compares correctly as text as long as every value
    is in the same zone, so values are converted to UTC and stored naive, and read
    back as aware UTC datetimes.
    """

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect):
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: the job store takes aware UTC times")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


metadata = sa.MetaData()

STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
_status_check = "status IN (" + ", ".join(f"'{s}'" for s in STATUSES) + ")"

# SQLite only auto-increments an INTEGER PRIMARY KEY (its rowid).
BigSerial = sa.BigInteger().with_variant(sa.Integer(), "sqlite")

jobs = sa.Table(
    "jobs",
    metadata,
    sa.Column("seq", BigSerial, primary_key=True, autoincrement=True),
    sa.Column("id", sa.String(32), nullable=False),
    sa.Column("status", sa.String(16), nullable=False),
    sa.Column("priority", sa.Integer, nullable=False, server_default="0"),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.Column("started_at", UTCDateTime),
    sa.Column("finished_at", UTCDateTime),
    # attempts: claims so far (the fencing token of the current one); releases:
    # claims handed back on shutdown, which do not count against max_attempts.
    sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
    sa.Column("releases", sa.Integer, nullable=False, server_default="0"),
    sa.Column("max_attempts", sa.Integer, nullable=False),
    sa.Column("progress", sa.Float, nullable=False, server_default="0"),
    sa.Column("error", sa.Text),
    sa.Column("stats", sa.JSON),
    sa.Column("scene", sa.JSON, nullable=False),
    sa.Column("output_format", sa.String(8), nullable=False),
    sa.Column("idempotency_key", sa.String(255)),
    sa.Column("body_sha256", sa.String(64), nullable=False),
    sa.Column("worker_id", sa.String(255)),
    sa.Column("lease_expires_at", UTCDateTime),
    sa.Column("heartbeat_at", UTCDateTime),
    sa.Column("image_key", sa.String(128)),
    sa.Column("expired", sa.Boolean, nullable=False, server_default=sa.false()),
    # not claimable before this (a job handed back after a storage fault, backing off).
    sa.Column("not_before", UTCDateTime),
    # farm controls (jobs.routing): a name, key=value labels, the tags a worker needs
    # (",a,b," sorted; "" for none).
    sa.Column("name", sa.String(200)),
    sa.Column("labels", sa.JSON),
    sa.Column("requires", sa.String(600), nullable=False, server_default=""),
    # events: where the terminal status is POSTed (jobs.webhooks), checked at submit.
    sa.Column("notify_url", sa.String(2048)),
    # a many-frame job's frames, and those succeeded (jobs.tasks.settle); 0 for a still
    sa.Column("frames_total", sa.Integer, nullable=False, server_default="0"),
    sa.Column("frames_done", sa.Integer, nullable=False, server_default="0"),
    sa.CheckConstraint(_status_check, name="ck_jobs_status"),
    sa.UniqueConstraint("id", name="uq_jobs_id"),
    sa.UniqueConstraint("idempotency_key", name="uq_jobs_idempotency_key"),
    sa.Index("ix_jobs_queue", "status", "priority", "seq"),
    sa.Index("ix_jobs_lease", "status", "lease_expires_at"),
    sa.Index("ix_jobs_finished", "status", "finished_at"),
)

claims = sa.Table(
    "job_claims",
    metadata,
    sa.Column("id", BigSerial, primary_key=True, autoincrement=True),
    sa.Column(
        "job_id",
        sa.String(32),
        sa.ForeignKey("jobs.id", ondelete="CASCADE", name="fk_job_claims_job_id"),
        nullable=False,
    ),
    sa.Column("attempt", sa.Integer, nullable=False),
    sa.Column("worker_id", sa.String(255), nullable=False),
    sa.Column("claimed_at", UTCDateTime, nullable=False),
    sa.Column("ended_at", UTCDateTime),
    sa.Column("outcome", sa.String(16)),
    sa.UniqueConstraint("job_id", "attempt", name="uq_job_claims_job_attempt"),
)

WORKER_STATES = ("active", "lost", "stopped")

workers = sa.Table(
    "workers",
    metadata,
    sa.Column("id", sa.String(255), primary_key=True),
    sa.Column("host", sa.String(255), nullable=False),
    sa.Column("pid", sa.Integer, nullable=False),
    sa.Column("device", sa.String(255)),
    sa.Column("started_at", UTCDateTime, nullable=False),
    sa.Column("last_heartbeat", UTCDateTime, nullable=False),
    # last_heartbeat + the worker's lease: silent past this, the worker is lost.
    sa.Column("lease_expires_at", UTCDateTime, nullable=False),
    sa.Column("current_job", sa.String(32)),
    sa.Column("jobs_done", sa.Integer, nullable=False, server_default="0"),
    sa.Column("state", sa.String(16), nullable=False),
    # why the worker is unhealthy (its storage is not writable); None when healthy.
    sa.Column("problem", sa.Text),
    # its prewarm (jobs.prewarm): {"state", "variants", "seconds"}; None before it starts.
    sa.Column("prewarm", sa.JSON),
    # the worker's tags (jobs.routing: ",a,b," sorted; "" for none).
    sa.Column("tags", sa.String(600), nullable=False, server_default=""),
    sa.CheckConstraint(
        "state IN (" + ", ".join(f"'{s}'" for s in WORKER_STATES) + ")", name="ck_workers_state"
    ),
    sa.Index("ix_workers_state", "state", "lease_expires_at"),
)

images = sa.Table(
    "images",
    metadata,
    sa.Column("image_key", sa.String(128), primary_key=True),
    sa.Column(
        "job_id",
        sa.String(32),
        sa.ForeignKey("jobs.id", ondelete="CASCADE", name="fk_images_job_id"),
        nullable=False,
    ),
    sa.Column("attempt", sa.Integer, nullable=False),
    sa.Column("format", sa.String(8), nullable=False),
    sa.Column("bytes", sa.LargeBinary, nullable=False),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.Index("ix_images_job_id", "job_id"),
)

# Uploaded mesh files (jobs.assets) when assets live in the database: the
# description in ``assets``, the bytes in ``asset_chunks`` rows of at most 8 MiB.
assets = sa.Table(
    "assets",
    metadata,
    sa.Column("id", sa.String(71), primary_key=True),  # "sha256:" + 64 hex digits
    sa.Column("size", sa.BigInteger, nullable=False),
    sa.Column("description", sa.JSON, nullable=False),
    sa.Column("created_at", UTCDateTime, nullable=False),
)

asset_chunks = sa.Table(
    "asset_chunks",
    metadata,
    sa.Column(
        "asset_id",
        sa.String(71),
        sa.ForeignKey("assets.id", ondelete="CASCADE", name="fk_asset_chunks_asset_id"),
        primary_key=True,
    ),
    sa.Column("seq", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("bytes", sa.LargeBinary, nullable=False),
)

# Frames and tiles: the units a worker claims (jobs.tasks). Every job submitted has at
# least one task (a still, untiled job exactly one); the job row keeps the aggregate.
# kind: "render" (a frame, or the rows y0..y1 of one: a tile) or "assemble" (the
# tiles of ``frame`` into its image; "waiting" until every tile has succeeded).
# attempt: the job's claim counter when this task was last claimed, the fencing
# token of every write the claim makes (unique per job, as job_claims.attempt).
TASK_STATUSES = (*STATUSES, "waiting")

tasks = sa.Table(
    "tasks",
    metadata,
    sa.Column("seq", BigSerial, primary_key=True, autoincrement=True),
    sa.Column(
        "job_id",
        sa.String(32),
        sa.ForeignKey("jobs.id", ondelete="CASCADE", name="fk_tasks_job_id"),
        nullable=False,
    ),
    sa.Column("n", sa.Integer, nullable=False),  # the task's place in its job, from 0
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("frame", sa.Integer),  # the frame's number; None for a still scene
    sa.Column("y0", sa.Integer),  # a tile's rows [y0, y1); None for a whole frame
    sa.Column("y1", sa.Integer),
    sa.Column("status", sa.String(16), nullable=False),
    sa.Column("attempt", sa.Integer, nullable=False, server_default="0"),
    # claims of this task, and those handed back (not counted against max_attempts)
    sa.Column("claims", sa.Integer, nullable=False, server_default="0"),
    sa.Column("releases", sa.Integer, nullable=False, server_default="0"),
    sa.Column("worker_id", sa.String(255)),
    sa.Column("progress", sa.Float, nullable=False, server_default="0"),
    sa.Column("lease_expires_at", UTCDateTime),
    sa.Column("not_before", UTCDateTime),
    sa.Column("started_at", UTCDateTime),
    sa.Column("finished_at", UTCDateTime),
    sa.Column("image_key", sa.String(128)),
    sa.Column("stats", sa.JSON),
    sa.Column("error", sa.Text),
    # the live preview of the rows finished so far (jobs.preview), written with
    # heartbeats; None until the render has run for preview_seconds
    sa.Column("preview", sa.LargeBinary),
    sa.CheckConstraint(
        "status IN (" + ", ".join(f"'{s}'" for s in TASK_STATUSES) + ")", name="ck_tasks_status"
    ),
    sa.UniqueConstraint("job_id", "n", name="uq_tasks_job_n"),
    sa.Index("ix_tasks_queue", "status", "job_id"),
    sa.Index("ix_tasks_lease", "status", "lease_expires_at"),
    sa.Index("ix_tasks_job_attempt", "job_id", "attempt"),
)

# Compiled OpenCL programs (jobs.binaries), one row per device, driver, source and
# options (``key`` hashes them); ``sha256`` is checked before a binary is loaded.
program_binaries = sa.Table(
    "program_binaries",
    metadata,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("device", sa.String(255), nullable=False),
    sa.Column("driver", sa.Text, nullable=False),
    sa.Column("source_sha256", sa.String(64), nullable=False),
    sa.Column("options", sa.Text, nullable=False),
    sa.Column("binary", sa.LargeBinary, nullable=False),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("created", UTCDateTime, nullable=False),
)

# --- events and webhooks (jobs.events, jobs.outbox): the log of job state changes
# that the SSE streams read (``id`` is the Last-Event-ID), and the webhook deliveries
# still owed, written in the transaction of the terminal status change.
events = sa.Table(
    "events",
    metadata,
    sa.Column("id", BigSerial, primary_key=True, autoincrement=True),
    sa.Column(
        "job_id",
        sa.String(32),
        sa.ForeignKey("jobs.id", ondelete="CASCADE", name="fk_events_job_id"),
        nullable=False,
    ),
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("data", sa.JSON, nullable=False),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.Index("ix_events_job_id", "job_id", "id"),
    sa.Index("ix_events_created_at", "created_at"),
)

webhook_outbox = sa.Table(
    "webhook_outbox",
    metadata,
    sa.Column("id", sa.String(40), primary_key=True),  # the webhook-id: "msg_" + 32 hex
    sa.Column(
        "job_id",
        sa.String(32),
        sa.ForeignKey("jobs.id", ondelete="CASCADE", name="fk_webhook_outbox_job_id"),
        nullable=False,
    ),
    sa.Column("url", sa.String(2048), nullable=False),
    sa.Column("body", sa.Text, nullable=False),  # the exact bytes signed and sent
    sa.Column("created_at", UTCDateTime, nullable=False),
    # due for its next attempt (a delivery in flight pushes it past its timeout).
    sa.Column("next_attempt_at", UTCDateTime, nullable=False),
    sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
    sa.Column("delivered_at", UTCDateTime),
    sa.Column("gave_up_at", UTCDateTime),
    sa.Column("last_error", sa.Text),
    sa.Index("ix_webhook_outbox_due", "delivered_at", "gave_up_at", "next_attempt_at"),
)
