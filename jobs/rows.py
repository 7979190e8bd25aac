"""Job rows as :class:`jobs.models.Job` records (shared by the queue and leases)."""

from __future__ import annotations

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.models import Job, JobNotFound, JobStatus
from jobs.schema import jobs as jobs_t

__all__ = ["JOB_COLUMNS", "get_job", "job_from_row"]

JOB_COLUMNS = [c for c in jobs_t.c if c.name not in ("seq", "releases", "lease_expires_at")]
"""What a :class:`Job` is made of (the rest is the queue's bookkeeping)."""


def job_from_row(row) -> Job:
    m = row._mapping
    return Job(
        id=m["id"],
        status=JobStatus(m["status"]),
        priority=m["priority"],
        created_at=m["created_at"],
        started_at=m["started_at"],
        finished_at=m["finished_at"],
        attempts=m["attempts"],
        max_attempts=m["max_attempts"],
        progress=m["progress"],
        error=m["error"],
        stats=m["stats"],
        scene=m.get("scene", {}),
        output_format=m["output_format"],
        idempotency_key=m["idempotency_key"],
        body_sha256=m["body_sha256"],
        worker_id=m["worker_id"],
        image_key=m["image_key"],
        expired=bool(m["expired"]),
    )


def get_job(conn: Connection, job_id: str) -> Job:
    row = conn.execute(sa.select(*JOB_COLUMNS).where(jobs_t.c.id == job_id)).first()
    if row is None:
        raise JobNotFound(job_id)
    return job_from_row(row)
