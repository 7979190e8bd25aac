"""Job rows as :class:`jobs.models.Job` records (shared by the queue and leases)."""

from __future__ import annotations

import dataclasses

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.models import Job, JobNotFound, JobStatus
from jobs.routing import decode_tags
from jobs.schema import jobs as jobs_t

__all__ = ["JOB_COLUMNS", "get_job", "job_from_row", "record"]

JOB_COLUMNS = [c for c in jobs_t.c if c.name not in ("seq", "releases", "lease_expires_at")]
"""What a :class:`Job` is made of (the rest is the queue's bookkeeping)."""


def record(cls, row, **overrides):
    """A ``cls`` dataclass from the row's columns of the same names, then ``overrides``."""
    m = row._mapping
    values = {f.name: m[f.name] for f in dataclasses.fields(cls) if f.name in m}
    return cls(**{**values, **overrides})


def job_from_row(row) -> Job:
    m = row._mapping
    return record(
        Job,
        row,
        status=JobStatus(m["status"]),
        scene=m.get("scene", {}),  # not loaded by list(include_scene=False)
        expired=bool(m["expired"]),
        labels=m.get("labels") or {},
        requires=decode_tags(m.get("requires")),
    )


def get_job(conn: Connection, job_id: str) -> Job:
    row = conn.execute(sa.select(*JOB_COLUMNS).where(jobs_t.c.id == job_id)).first()
    if row is None:
        raise JobNotFound(job_id)
    return job_from_row(row)
